"""``prob3d-eval-table``: several ``ns-eval`` / ``prob3d-eval-protocol`` JSONs as one table shaped like Table 5.3.

Example: ``prob3d-eval-table nerfacto=runs/a.json nerfbusters=runs/b.json --output-path table.md`` writes ``table.md``
and ``table.csv`` (rows = methods, columns = PSNR, SSIM, LPIPS, depth, disparity, normal angles, coverage). A row is
named ``NAME=`` or, without it, by the JSON's ``method_name``. Several JSONs with one name (one per scene:
``dsds=a/dsds.json dsds=b/dsds.json``) make one row as Table 5.3 does: each JSON already holds the mean over its
frames, and the row is the mean of those over the scenes (its ``_std`` in the CSV is the spread over scenes, and
``scenes`` the count). ``null`` (undefined) values are left out of the mean. ``--panels DIR`` also writes, per evaluation image,
``render | GT | visibility | error`` PNG panels from the per-image arrays that ``prob3d-eval-protocol --render-output-path`` or
``ns-eval --render-output-path`` saved (``renders_dir`` in the JSON, or ``--renders NAME=DIR``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import tyro

from prob3d_plugins.protocol.results import EvalTableArgs, write_table
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, write the table, and return the exit status (2 on bad input)."""
    args = tyro.cli(EvalTableArgs, args=argv, prog="prob3d-eval-table", description=__doc__)

    def work() -> None:
        print(write_table(args), end="")

    return run_tool("prob3d-eval-table", work)


entrypoint = entrypoint_for(main)
