"""handctl: hand tracking with a stretch glove, three IMUs and a head-mounted depth camera."""

__version__ = "0.1.0"
