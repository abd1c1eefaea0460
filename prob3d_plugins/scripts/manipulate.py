"""``prob3d-manipulate TASK --load-config CONFIG``: render a manipulation of a trained ``disentangled-nerf`` run
(thesis 6.2).

Tasks (one tyro subcommand each, as ``prob3d-kplanes``): ``remove`` (the background alone), ``transform``
(move/rotate/scale the foreground; eq 6.3), ``camouflage`` (eq 6.4), ``non-negative`` (eq 6.5) and ``semantic``
(CLIP text prompt; eqs 6.6-6.8). ``prob3d-manipulate TASK --help`` lists a task's options.

Examples::

    prob3d-manipulate remove --load-config outputs/scene/disentangled-nerf-small/run/config.yml
    prob3d-manipulate transform --load-config CONFIG --translation 0.2 0 0 --rotation-deg 0 0 45 --video
    prob3d-manipulate semantic --load-config CONFIG --prompt "a strawberry" --clip-weights ~/clip/ViT-B-32.bin
    prob3d-manipulate transform --load-config CONFIG --scene-edit --evaluate   # toy scenes: the exact edited renders
    prob3d-manipulate remove --load-config CONFIG --object 2   # several objects: remove object 2 only

It renders the evaluation cameras (``--cameras train`` for the training ones, or ``--camera-path`` with an
``ns-render``/viewer camera path JSON) into ``--output-dir`` (default: ``RUN/manipulations/TASK``):
``rgb/NNNNN.png``, ``depth/NNNNN.npy`` (the model's depth units), ``disparity/NNNNN.png``, extra outputs
(foreground, residual) as PNGs, ``rgb.mp4`` with ``--video``, ``edit.pt`` (the optimised field of camouflage /
non-negative / semantic) and ``manipulation.json`` (parameters, losses, seconds per frame). Existing outputs are not
overwritten without ``--overwrite``.
"""

from __future__ import annotations

import warnings
from typing import Optional, Sequence, Union

import tyro
from typing_extensions import Annotated

from prob3d_plugins.disentangle.manipulate import TASKS, Task, output_dir, run
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool

TOOL = "prob3d-manipulate"

Command = Union[tuple(Annotated[cls, tyro.conf.subcommand(name)] for name, cls in TASKS.items())]  # type: ignore[misc]
"""The subcommands of ``prob3d-manipulate``: one per task of :data:`prob3d_plugins.disentangle.manipulate.TASKS`."""


def parse(argv: Optional[Sequence[str]] = None) -> Task:
    """``TASK --load-config CONFIG [OPTIONS]`` -> the task's options (tyro; exits with status 2 on a bad option)."""
    return tyro.cli(Command, args=argv, prog=TOOL, description=__doc__)  # type: ignore[arg-type]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse the subcommand, render, print a summary; returns the exit status (2 on bad input)."""
    task = parse(argv)

    def work() -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            report = run(task)
        seconds = report["seconds_per_frame"]
        print(f"{report['task']}: {report['frames']} frames in {output_dir(task)} ({seconds:.2f} s per frame)")

    # ValueError: the geometry and evaluation helpers' bad-input errors (a zero --scale, --evaluate on a scene
    # without exact renders, an unknown --clip-model), printed as one line as before
    return run_tool(TOOL, work, bad_input=(ValueError,))


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
