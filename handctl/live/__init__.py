"""Live tracking: the fusion engine on a running rig, streamed to Foxglove (``handctl track``)."""
