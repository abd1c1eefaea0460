"""The ``-small`` presets' cosine schedules follow ``--max-num-iterations`` (nerfstudio's rises again past max_steps)."""

from __future__ import annotations

import contextlib
import io
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from nerfstudio.engine.schedulers import CosineDecaySchedulerConfig

from prob3d_plugins.common.schedule_trainer import follow_max_iterations


def _parsed(args: list[str]):
    """The config ``ns-train ARGS`` builds (tyro on nerfstudio's registered method union)."""
    import tyro
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

    with contextlib.redirect_stdout(io.StringIO()):
        return tyro.cli(AnnotatedBaseConfigUnion, args=args)


def _learning_rates(config, steps: np.ndarray) -> dict[str, np.ndarray]:
    """Learning rates of each parameter group at ``steps``, from the optimizers the method's trainer builds."""
    trainer = config.setup(local_rank=0, world_size=1)
    params = {name: [torch.nn.Parameter(torch.zeros(1))] for name in config.optimizers}
    trainer.pipeline = SimpleNamespace(get_param_groups=lambda: params)
    optimizers = trainer.setup_optimizers()
    out = {}
    for name, sched in optimizers.schedulers.items():
        lr0 = config.optimizers[name]["optimizer"].lr
        out[name] = np.array([lr0 * sched.lr_lambdas[0](int(s)) for s in steps])
    return out


@pytest.mark.parametrize("method", ["kplanes-small", "kplanes-dynamic-small", "kplanes-appearance-small"])
def test_small_schedule_decays_over_a_longer_run(method):
    config = _parsed([method, "--max-num-iterations", "3000"])
    warm = max(s["scheduler"].warm_up_end for s in config.optimizers.values())
    steps = np.arange(warm, 3000)
    for name, lr in _learning_rates(config, steps).items():
        assert np.all(np.diff(lr) <= 1e-12), f"{name}: the learning rate rises again within the run"
        # halfway through the 3000 steps the cosine is at half its height, not at the preset's end (1000) or rising
        assert lr[np.searchsorted(steps, 1500)] == pytest.approx(0.5 * lr[0], rel=0.05)
        assert lr[-1] < 1e-3 * lr[0]


def test_disabled_follow_keeps_nerfstudio_behaviour():
    """Without the tie, nerfstudio's cosine schedule climbs back up after the preset's 1000 steps."""
    config = _parsed(["kplanes-small", "--max-num-iterations", "3000", "--schedules-follow-max-iterations", "False"])
    lr = _learning_rates(config, np.array([1000, 2000]))["fields"]
    assert lr[1] > 100 * max(lr[0], 1e-12)


def test_follow_copies_and_shortens_warm_up_of_very_short_runs():
    groups = {"fields": {"optimizer": None, "scheduler": CosineDecaySchedulerConfig(warm_up_end=50, max_steps=1000)}}
    out, changed = follow_max_iterations(groups, 400)
    assert changed == ["fields"] and out["fields"]["scheduler"].max_steps == 400
    assert out["fields"]["scheduler"].warm_up_end == 50
    assert groups["fields"]["scheduler"].max_steps == 1000  # the preset is not modified
    short, _ = follow_max_iterations(groups, 40)
    assert short["fields"]["scheduler"].warm_up_end == 2 and short["fields"]["scheduler"].max_steps == 40
