"""One line says which package `ns-train kplanes` runs when kplanes-nerfstudio registers the same name."""

from __future__ import annotations

from importlib.metadata import EntryPoint, EntryPoints

import pytest

from prob3d_plugins.common import plugin_conflicts


class _Dist:
    def __init__(self, name: str) -> None:
        self.metadata = {"Name": name}


def _ep(name: str, value: str, dist: str) -> EntryPoint:
    return EntryPoint(name, value, plugin_conflicts.GROUP)._for(_Dist(dist))


@pytest.mark.parametrize("first", ["kplanes-nerfstudio", "prob3d"])
def test_shared_method_names_name_the_first_distribution_as_nerfstudio_picks_it(
    monkeypatch: pytest.MonkeyPatch, first: str
) -> None:
    ours = [_ep("kplanes", "prob3d_plugins.method_configs.kplanes:kplanes_method", "prob3d")]
    ours.append(_ep("kplanes-small", "prob3d_plugins.method_configs.kplanes:kplanes_small_method", "prob3d"))
    theirs = [_ep("kplanes", "kplanes.kplanes_configs:kplanes_method", "kplanes-nerfstudio")]
    theirs.append(_ep("other", "x:y", "kplanes-nerfstudio"))
    eps = EntryPoints(theirs + ours if first == "kplanes-nerfstudio" else ours + theirs)
    assert eps["kplanes"].dist.metadata["Name"] == first  # what nerfstudio's discover_methods loads
    monkeypatch.setattr(plugin_conflicts, "entry_points", lambda group: eps)
    (conflict,) = plugin_conflicts.method_conflicts()
    assert conflict.name == "kplanes" and conflict.winner == first
    other = "prob3d" if first != "prob3d" else "kplanes-nerfstudio"
    assert conflict.others == (other,)
    line = conflict.message()
    assert "\n" not in line and f"`ns-train kplanes` runs {first}'s method" in line and other in line


def test_real_entry_points_hold_ours_and_no_conflict_without_kplanes_nerfstudio() -> None:
    from importlib.metadata import distributions

    eps = plugin_conflicts.entry_points(group=plugin_conflicts.GROUP)
    assert eps["kplanes"].dist.metadata["Name"] == "prob3d"
    if not any(d.metadata["Name"] == "kplanes-nerfstudio" for d in distributions()):
        assert plugin_conflicts.method_conflicts() == []
