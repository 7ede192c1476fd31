"""Denoise: fuses the tracks of the site's cameras into the one `trajectories` stream."""
