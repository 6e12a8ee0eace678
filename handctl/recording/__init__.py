"""Recording takes: the recorder, its clock and device health."""
