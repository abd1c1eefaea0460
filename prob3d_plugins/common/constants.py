"""Constants shared by the scene generator and the data parsers that read its scenes (no imports, cheap to load).

The toy collections of ``prob3d-make-scene collection`` place every object inside the box ``[-SCENE_BOUND,
SCENE_BOUND]^3``; the ``prob3d-collection`` parser gives nerfstudio that box as the scene box, and the triplane-latent
model and the auto-decoder put their triplanes over it.
"""

from __future__ import annotations

__all__ = ["COLLECTION_HEIGHT_RANGE", "SCENE_BOUND"]

SCENE_BOUND = 0.75
"""Half side of the axis-aligned box that holds every object of a toy collection."""
COLLECTION_HEIGHT_RANGE = (0.7, 1.0)
"""Largest extent of a collection object (drawn uniformly in this range): centred on the origin and turned about z,
an object this size reaches at most ``max / 2 * sqrt(2)`` = 0.71 from the z axis and ``max / 2`` along it, inside
:data:`SCENE_BOUND`."""
