"""The paper's experiments (Tr1-Te1, Tr5-Te1, Tr4-TeU on the simulated hand; own-sensor and cross-sensor on
the real sensors) as one command, ``tactile-experiments``, with tables, figures and a report."""

from training.experiments.profiles import PROFILES, Family, Profile, get_profile

__all__ = ["PROFILES", "Profile", "Family", "get_profile"]
