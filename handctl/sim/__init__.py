"""The simulated rig: subjects, motion, sensor models and renderers that produce sessions."""
