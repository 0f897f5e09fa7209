"""Core of the tactile-perception system.

Contact-target definitions, the one image preprocessing pipeline, frame decoding, the dataset reader,
the model factory and the checkpoint format. Both ``training`` and ``service`` import this package;
it imports neither of them.
"""

__version__ = "0.1.0"
