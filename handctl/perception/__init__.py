"""Depth perception: hand crop, depth-to-pose network, heatmap confidence."""
