"""Frames: from a raw ToF frame to a cloud ready for registration."""
