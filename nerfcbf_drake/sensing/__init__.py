"""Sensing: cameras and rigs on the body, Drake's offscreen renders, real depth-sensor models."""
