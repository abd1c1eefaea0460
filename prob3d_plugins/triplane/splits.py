"""Validation and test instances of a collection's held-out split.

``prob3d-make-scene collection --num-validation K`` marks the first ``K`` held-out instances ``"role":
"validation"`` (every choice of a default is made on them) and the others ``"role": "test"`` (reported only) in
``collection.json``. A collection made without the option has held-out instances without roles: only the
``heldout`` split (all of them) exists there, and nothing chosen on it may be reported as a test result.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.triplane.dataparser import read_collection

HeldoutSplit = Literal["validation", "test", "heldout"]
"""``validation`` / ``test``: the held-out instances of that role; ``heldout``: all held-out instances."""
HELDOUT_SPLITS = ("validation", "test", "heldout")


class SplitError(Prob3dError, ValueError):
    """A split the collection does not have, or a scene outside the asked split."""


def heldout_instances(root: Path, split: HeldoutSplit) -> list[str]:
    """Folder names of the held-out instances of ``split``, in collection order (:class:`SplitError` with a one-line
    message if the collection has no roles and ``split`` is not ``heldout``, or if the split is empty)."""
    if split not in HELDOUT_SPLITS:
        raise SplitError(f"unknown split {split!r}; choose from {', '.join(HELDOUT_SPLITS)}")
    heldout = [i for i in read_collection(root)["instances"] if i.get("split", "train") == "heldout"]
    if split == "heldout":
        names = [str(i["path"]) for i in heldout]
    else:
        if not any("role" in i for i in heldout):
            raise SplitError(
                f"collection {root} has no validation/test roles (made without --num-validation); "
                f"regenerate it with prob3d-make-scene collection --num-validation K, or use the split 'heldout'"
            )
        names = [str(i["path"]) for i in heldout if i.get("role") == split]
    if not names:
        raise SplitError(f"collection {root} has no {split} instances")
    return names


def check_scenes_in_split(root: Path, scenes: list[str], split: HeldoutSplit) -> list[str]:
    """``scenes`` (folder names or instance numbers) as folder names, each required to be in ``split``."""
    allowed = heldout_instances(root, split)
    numbers = {str(i.get("instance")): str(i["path"]) for i in read_collection(root)["instances"]}
    out = []
    for scene in scenes:
        name = numbers.get(scene, scene)
        if name not in allowed:
            raise SplitError(f"scene {scene!r} is not a {split} instance of {root}; {split}: {', '.join(allowed)}")
        out.append(name)
    return out
