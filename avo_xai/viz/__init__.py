"""Figures and overlays: pure numpy / OpenCV / matplotlib functions that know nothing of models."""
