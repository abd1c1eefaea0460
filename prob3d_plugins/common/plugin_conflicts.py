"""Say which plugin runs when another installed package registers a method under one of our names.

nerfstudio 1.1.5 lists ``kplanes`` and ``kplanes-dynamic`` as external methods of the ``kplanes-nerfstudio`` package,
and that package registers them under the same entry-point names as prob3d. nerfstudio's ``discover_methods`` takes
``entry_points(group="nerfstudio.method_configs")[name]``, the *first* distribution on the path that registers
``name``, so which implementation ``ns-train kplanes`` runs depends on install order. :func:`method_conflicts` reads
the same entry points the same way (without loading the other package) and :func:`note_method_conflicts` prints one
line per shared name, once per process.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points

__all__ = ["MethodConflict", "method_conflicts", "note_method_conflicts"]

GROUP = "nerfstudio.method_configs"
OUR_DIST = "prob3d"
_NOTED = False


@dataclass(frozen=True)
class MethodConflict:
    """A method entry-point name registered by prob3d and by other distributions."""

    name: str
    """The entry-point (and ``ns-train``) name."""
    winner: str
    """Distribution whose method nerfstudio runs (the first one on the path, as ``discover_methods`` picks it)."""
    others: tuple[str, ...]
    """The other distributions that register the name."""

    def message(self) -> str:
        """One line for the console."""
        loser = ", ".join(self.others)
        how = "uninstall it or reinstall prob3d" if self.winner != OUR_DIST else f"uninstall {loser} to silence this"
        return f"prob3d: `ns-train {self.name}` runs {self.winner}'s method; {loser} also registers it ({how})."


def _dist_name(ep: EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return (dist.metadata["Name"] if dist is not None else None) or "?"


def method_conflicts() -> list[MethodConflict]:
    """The method names prob3d shares with other installed distributions, and which one nerfstudio runs."""
    eps = entry_points(group=GROUP)
    conflicts = []
    for name in sorted(eps.names):
        owners = [_dist_name(ep) for ep in eps if ep.name == name]
        if len(set(owners)) > 1 and OUR_DIST in owners:
            winner = _dist_name(eps[name])
            conflicts.append(MethodConflict(name, winner, tuple(o for o in dict.fromkeys(owners) if o != winner)))
    return conflicts


def note_method_conflicts() -> list[MethodConflict]:
    """Print :func:`method_conflicts` once per process (to stderr); returns them."""
    global _NOTED
    if _NOTED:
        return []
    _NOTED = True
    found = method_conflicts()
    for conflict in found:
        print(conflict.message(), file=sys.stderr)
    return found
