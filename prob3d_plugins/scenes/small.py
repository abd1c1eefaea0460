"""Small generated scenes for timing and profiling runs (``benchmarks/profile_step.py``, ``throughput_benchmark.py``,
``gpu_check.py``): one per kind a method trains on, made once and reused (``generate`` skips an identical dataset)."""

from __future__ import annotations

from pathlib import Path

from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.generate import (
    CollectionOptions,
    DynamicOptions,
    ObjectRemovalOptions,
    SceneOptions,
    StaticOptions,
    generate,
)

KINDS = ("static", "dynamic", "object-removal", "collection")
"""The scene kinds :func:`small_scene` makes."""


def small_scene(kind: str, root: Path, resolution: int) -> Path:
    """Generate (or reuse) ``root/<kind>_<resolution>``: static and dynamic scenes of 20 training and 4 evaluation
        views, an object-removal scene of 10 + 4, a collection of 4 instances (1 held out) of 6 + 2 views. A folder that
    holds a finished scene (its ``prob3d_scene.json``) is reused as it is."""
    out = Path(root) / f"{kind}_{resolution}"
    if (out / "prob3d_scene.json").is_file():
        return out  # made by an earlier call: reused without building the options
    common = dict(out=out, resolution=resolution, progress=False, overwrite=True)
    options: SceneOptions
    if kind == "static":
        options = StaticOptions(num_train=20, num_eval=4, **common)
    elif kind == "dynamic":
        options = DynamicOptions(num_train=20, num_eval=4, **common)
    elif kind == "object-removal":
        options = ObjectRemovalOptions(num_train=10, num_eval=4, **common)
    elif kind == "collection":
        options = CollectionOptions(num_instances=4, num_heldout=1, num_train=6, num_eval=2, **common)
    else:
        raise SceneError(f"unknown scene kind {kind!r}; one of {KINDS}")
    generate(options)
    return out
