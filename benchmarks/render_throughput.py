"""Renderer throughput (primary rays per second, ray casting + shading, no file I/O) on the static scene.

Usage: python benchmarks/render_throughput.py [--resolution 256] [--views 8]
"""

from __future__ import annotations

import argparse
import time

from prob3d_plugins.scenes import kinds
from prob3d_plugins.scenes.render import render


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--mesh", default="bunny")
    args = parser.parse_args()
    (spec,) = kinds.static_scene(args.mesh, args.resolution, args.views, 1, 50.0, 0)
    frames = spec.frames[: args.views]
    render(frames[0].objects, frames[0].camera)  # build the BVHs once
    start = time.perf_counter()
    for frame in frames:
        render(frame.objects, frame.camera)
    seconds = time.perf_counter() - start
    rays = args.views * args.resolution**2
    objects = len(frames[0].objects)
    print(
        f"{rays} rays, {objects} objects, {seconds:.2f} s: {rays / seconds / 1e6:.3f} M rays/s (cast + shade, no I/O)"
    )


if __name__ == "__main__":
    main()
