"""Synthetic tabletop scenes and the demo built on them."""
