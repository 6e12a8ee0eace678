"""Glove model (paper Sec. 4.2): datasets, the sensor-to-pose networks, base training and
personalisation (fine-tuning, side-tuning) from depth labels."""
