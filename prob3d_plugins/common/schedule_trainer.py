"""A nerfstudio ``Trainer`` whose cosine learning-rate schedules end at ``--max-num-iterations``.

nerfstudio's ``CosineDecayScheduler`` computes ``cos(pi * progress)`` with ``progress = (step - warm_up_end) /
(max_steps - warm_up_end)``; past ``max_steps`` the progress exceeds 1 and the learning rate rises again (back to its
initial value at ``2 * max_steps``). A preset's ``max_steps`` is written for its default length, so
``ns-train kplanes-small --max-num-iterations 3000`` would decay to zero at step 1000 and then climb back up.
:class:`ScheduleFollowingTrainer` sets every cosine schedule's ``max_steps`` to the run's ``max_num_iterations``
when it builds the optimizers, so a longer run decays over its whole length. The warm-up is kept unless the run is
not longer than it; then it becomes 1/20 of the run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Type

from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.engine.schedulers import CosineDecaySchedulerConfig
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.rich_utils import CONSOLE


def follow_max_iterations(optimizers: dict, max_num_iterations: int) -> tuple[dict, list[str]]:
    """A copy of nerfstudio's ``optimizers`` dict whose cosine schedules end at ``max_num_iterations``.

    Returns the new dict and the names of the parameter groups whose ``max_steps`` changed.
    """
    out, changed = {}, []
    for name, group in optimizers.items():
        group = dict(group)
        sched = group.get("scheduler")
        if isinstance(sched, CosineDecaySchedulerConfig) and sched.max_steps != max_num_iterations:
            warm = sched.warm_up_end if sched.warm_up_end < max_num_iterations else max_num_iterations // 20
            group["scheduler"] = dataclasses.replace(sched, max_steps=max_num_iterations, warm_up_end=warm)
            changed.append(name)
        out[name] = group
    return out, changed


@dataclass
class ScheduleFollowingTrainerConfig(TrainerConfig):
    """nerfstudio's ``TrainerConfig`` with cosine schedules tied to ``max_num_iterations``."""

    _target: Type = field(default_factory=lambda: ScheduleFollowingTrainer)
    """Target class to instantiate."""
    schedules_follow_max_iterations: bool = True
    """Set every cosine schedule's ``max_steps`` to ``max_num_iterations`` at start, so the learning rate decays
    over the whole run instead of rising again past the preset's length (False keeps the configured ``max_steps``)."""


class ScheduleFollowingTrainer(Trainer):
    """``Trainer`` that stretches (or shortens) cosine schedules to the run length (see the module docstring)."""

    config: ScheduleFollowingTrainerConfig

    def setup_optimizers(self) -> Optimizers:
        optimizers = self.config.optimizers.copy()
        if getattr(self.config, "schedules_follow_max_iterations", True):
            optimizers, changed = follow_max_iterations(optimizers, self.config.max_num_iterations)
            if changed:
                CONSOLE.print(
                    f"cosine learning-rate schedules of {', '.join(changed)} end at step "
                    f"{self.config.max_num_iterations} (--max-num-iterations)"
                )
        return Optimizers(optimizers, self.pipeline.get_param_groups())
