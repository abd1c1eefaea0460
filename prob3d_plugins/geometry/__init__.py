"""Geometry shared by losses and evaluation: frustum visibility counts (one home for eq 5.11's V and the
two-video visibility masks)."""
