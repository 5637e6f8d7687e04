"""Scenes: reading scene files, registering them with Drake, added boxes, exact distance, free
space."""
