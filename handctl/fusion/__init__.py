"""Sensor fusion: local hand-pose fusion (Sec. 4.3) and global hand tracking (Sec. 5.4)."""
