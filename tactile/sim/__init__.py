"""Simulated TacTip fingertips: labelled frames with forces for every experiment.

``random_fingertip`` / ``hand_fingertips`` draw fingertips, ``render_frames`` renders frames in memory,
``contact_forces`` gives the forces of a pose, ``generate`` writes sensor folders in the Bristol layout
(what ``tactile-sim generate`` runs). The model and its constants are described in docs/sim.md.
"""

from tactile.sim.hand import calibrate_pin_radius, hand_fingertips, random_fingertip
from tactile.sim.model import (
    FORCE_COLUMNS,
    POSE_COLUMNS,
    Fingertip,
    SimError,
    contact_forces,
    contact_mechanics,
    deform_pins,
    force_bounds,
    sample_poses,
)
from tactile.sim.render import pin_ellipses, render_frames

__all__ = [
    "FORCE_COLUMNS",
    "POSE_COLUMNS",
    "Fingertip",
    "SimError",
    "contact_forces",
    "contact_mechanics",
    "deform_pins",
    "calibrate_pin_radius",
    "force_bounds",
    "hand_fingertips",
    "random_fingertip",
    "sample_poses",
    "pin_ellipses",
    "render_frames",
]
