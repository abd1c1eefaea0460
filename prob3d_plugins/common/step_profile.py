"""Where one training step's time goes: a ``torch.profiler`` trace of real ``Trainer`` steps, grouped into shares.

Used by ``benchmarks/profile_step.py`` (the grouped table) and ``benchmarks/throughput_benchmark.py`` (steps per
second). :func:`train_step` is one iteration as ``Trainer.train`` runs it (the callbacks before, ``train_iteration``:
forward, backward, optimiser and scheduler step, the callbacks after) without the logging and evaluation of the loop.

Grouping (:func:`profile_steps`): every module of the model is labelled once by what it is and whom it belongs to
(``proposal:planes``, ``field:mlp``, ``renderer``, ...), the data manager, the losses and the optimiser by wrapping
their methods. The profiler's ``record_function`` ranges carry the labels; each op's exclusive (self) CPU time goes to
its innermost label. Backward ops are attributed to the label of the forward op that created their autograd node
(the profiler's ``sequence_nr``), so the table splits every share into forward and backward.
"""

from __future__ import annotations

import contextlib
import copy
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import torch
from torch import nn

PHASES = ("datamanager", "forward", "losses", "backward", "optimizer", "callbacks")
"""The phases of a step, in order."""

SHARES = (
    "proposal networks",
    "plane sampling / grid encoding",
    "MLPs",
    "renderer",
    "losses / regularisers",
    "data manager",
    "optimiser step",
    "other model code",
    "other",
)
"""The shares of :func:`share_of`, in the order of the tables."""


METHODS = (
    "kplanes-small-hybrid",
    "kplanes-small-explicit",
    "kplanes-dynamic-small",
    "disentangled-nerf-small",
    "triplane-latent-small",
    "nerfbusters-small",
)
"""The CPU presets profiled and timed (``kplanes-small-<decoder>`` is ``kplanes-small`` with that decoder)."""

SCENE_OF = {
    "kplanes-small-hybrid": "static",
    "kplanes-small-explicit": "static",
    "kplanes-dynamic-small": "dynamic",
    "disentangled-nerf-small": "object-removal",
    "triplane-latent-small": "collection",
    "nerfbusters-small": "static",
    "kplanes": "static",
    "kplanes-dynamic": "dynamic",
    "disentangled-nerf": "object-removal",
    "triplane-latent": "collection",
    "nerfbusters": "static",
}
"""The scene kind (:func:`prob3d_plugins.scenes.small.small_scene`) each method trains on with its own parser."""

BIG = 10**9


def method_config(method: str, data: Path, out: Path, device: str = "cpu", rays: Optional[int] = None) -> Any:
    """A deep copy of the registered preset of ``method`` (``kplanes-small-<decoder>`` picks the decoder) that reads
    ``data`` with the preset's own parser, on ``device``, without saving or evaluating (no mixed precision on the
    CPU); ``rays`` overrides the preset's rays per batch."""
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.common import compat

    compat.apply()  # offline LPIPS, the CPU defaults (also applied by importing any method config)
    name, decoder = method, None
    if method.startswith("kplanes-small-"):
        name, decoder = "kplanes-small", method.rsplit("-", 1)[1]
    config = copy.deepcopy(all_methods[name])
    if decoder is not None:
        config.pipeline.model.decoder = decoder
    dm = config.pipeline.datamanager
    dm.data = data
    if rays is not None:
        dm.train_num_rays_per_batch = rays
    config.machine.device_type = device
    if device == "cpu":
        config.mixed_precision = False
    config.vis = "tensorboard"
    config.output_dir = Path(out) / "runs"
    config.experiment_name = method
    config.max_num_iterations = BIG
    config.steps_per_save = BIG
    config.steps_per_eval_batch = BIG
    config.steps_per_eval_image = BIG
    config.steps_per_eval_all_images = BIG
    config.logging.local_writer.enable = False
    config.set_timestamp()
    return config


def default_start(method: str) -> int:
    """The step index timing runs start at: 200 for the K-Planes presets, whose proposal networks get gradients on
    every step of their 200-step warm-up and on every 5th step after it (the sampler follows the step index the
    callbacks are given, so starting there times the steady state without training 200 steps first), else 0."""
    return 200 if method.startswith("kplanes") or method.startswith("disentangled") else 0


def default_warmup(method: str) -> int:
    """Untimed steps before timing (lazy set-up, the first batches, the always-update first 10 sampler calls)."""
    return 12


def set_up(config: Any, seed: int = 0) -> Any:
    """A set-up Trainer of ``config`` (training split), every generator seeded with ``seed``."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def train_step(trainer: Any, step: int) -> float:
    """One training iteration of ``trainer`` (a set-up nerfstudio ``Trainer``) as its loop runs it; the loss."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    loss, _, _ = trainer.train_iteration(step)
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
    return float(loss.detach())


def _module_label(name: str, module: nn.Module) -> Optional[str]:
    """The label of a model sub-module by its class and owner (the model's top-level attribute), or None."""
    top = name.split(".")[0]
    owner = "proposal" if top in ("proposal_networks", "proposal_sampler") else top
    kind = type(module).__name__
    if "Renderer" in kind:
        return "renderer"
    if "Sampler" in kind:
        return f"{owner}:sampler"
    if kind == "SHEncoding":
        return f"{owner}:direction encoding"
    if "Encoding" in kind or kind in ("PlaneGroup", "TriplaneDecoder"):
        return f"{owner}:planes"
    if kind in ("MLP", "Linear", "Sequential", "MLPWithHashEncoding") and not any(
        isinstance(m, (nn.Conv2d, nn.Conv3d)) for m in module.modules()
    ):
        return f"{owner}:mlp"
    if "." not in name:
        return owner  # any other top-level module (a prior, a latent table, a camera optimiser)
    if top == "proposal_networks" and name.count(".") == 1:
        return "proposal:other"
    return None


class _Labeller:
    """Forward pre/post hooks that open and close a ``record_function`` range per labelled module."""

    def __init__(self) -> None:
        self.stack: list[Any] = []
        self.handles: list[Any] = []

    def enter(self, label: str) -> None:
        rf = torch.autograd.profiler.record_function(f"#{label}")
        rf.__enter__()
        self.stack.append(rf)

    def exit(self) -> None:
        if self.stack:
            self.stack.pop().__exit__(None, None, None)

    def hook_module(self, module: nn.Module, label: str) -> None:
        self.handles.append(module.register_forward_pre_hook(lambda *_: self.enter(label)))
        self.handles.append(module.register_forward_hook(lambda *_: self.exit()))

    def wrap(self, obj: Any, attr: str, label: str) -> None:
        original = getattr(obj, attr)

        def wrapped(*args: Any, **kwargs: Any) -> Any:
            with torch.autograd.profiler.record_function(f"#{label}"):
                return original(*args, **kwargs)

        setattr(obj, attr, wrapped)
        self.handles.append(_Restore(obj, attr))

    def remove(self) -> None:
        for h in self.handles:
            h.remove()
        self.handles.clear()


@dataclass
class _Restore:
    obj: Any
    attr: str

    def remove(self) -> None:
        with contextlib.suppress(AttributeError):
            delattr(self.obj, self.attr)  # the instance attribute shadowed the class's method


@contextlib.contextmanager
def labelled(trainer: Any) -> Iterator[None]:
    """Label the model's modules and the pipeline's phases for :func:`profile_steps` (removed on exit)."""
    lab = _Labeller()
    model = trainer.pipeline.model
    labels: dict[str, str] = {}
    for name, module in model.named_modules():
        if not name:
            continue
        label = _module_label(name, module)
        if label is None:
            continue
        parent = name.rsplit(".", 1)[0] if "." in name else ""
        inherited = next((labels[p] for p in _prefixes(parent) if p in labels), None)
        if inherited == label:
            continue  # the enclosing module has the same label already
        labels[name] = label
        lab.hook_module(module, label)
    dm = trainer.pipeline.datamanager
    lab.wrap(dm, "next_train", "datamanager")
    lab.wrap(model, "get_metrics_dict", "losses")
    lab.wrap(model, "get_loss_dict", "losses")
    lab.wrap(model, "get_outputs", "forward")
    for attr in ("zero_grad_some", "optimizer_scaler_step_some", "scheduler_step_all"):
        lab.wrap(trainer.optimizers, attr, "optimizer")
    try:
        yield
    finally:
        lab.remove()


def _prefixes(name: str) -> list[str]:
    parts = name.split(".") if name else []
    return [".".join(parts[:i]) for i in range(len(parts), 0, -1)]


def share_of(label: str) -> str:
    """The share of the issue's table that a fine label belongs to."""
    if label.startswith("proposal"):
        return "proposal networks"
    if label.endswith(":planes"):
        return "plane sampling / grid encoding"
    if label.endswith(":mlp") or label.endswith(":direction encoding"):
        return "MLPs"
    if label == "renderer":
        return "renderer"
    if label == "losses":
        return "losses / regularisers"
    if label == "datamanager":
        return "data manager"
    if label == "optimizer":
        return "optimiser step"
    if label in ("forward",) or ":" in label or label in ("field",):
        return "other model code"
    return "other"


@dataclass
class StepProfile:
    """Milliseconds per step by fine label and pass (``fwd``/``bwd``), and the unprofiled step time."""

    method: str
    steps: int
    ms: dict[tuple[str, str], float] = field(default_factory=dict)
    grid_sample_ms: dict[str, float] = field(default_factory=dict)
    unprofiled_ms_per_step: float = float("nan")

    @property
    def total_ms(self) -> float:
        """Profiled milliseconds per step (the profiler adds its own overhead to every op)."""
        return sum(self.ms.values())

    def shares(self) -> dict[str, dict[str, float]]:
        """Per share of :data:`SHARES`: forward and backward milliseconds per step."""
        out = {s: {"fwd": 0.0, "bwd": 0.0} for s in SHARES}
        for (label, kind), ms in self.ms.items():
            out[share_of(label)][kind] += ms
        return out


def _attribute(events: Any) -> tuple[dict[tuple[str, str], float], dict[str, float]]:
    """(self CPU ms by (label, fwd|bwd), grid_sample ms by fwd|bwd) summed over the profiled events."""
    label_of: dict[int, str] = {}  # event id -> innermost label (forward) or "bwd:<label>"
    seq_label: dict[int, str] = {}
    evs = sorted(events, key=lambda e: e.time_range.start)

    def innermost(e: Any) -> str:
        p = e
        while p is not None:
            if p.name.startswith("#"):
                return p.name[1:]
            if p.name.startswith("autograd::engine::evaluate_function"):
                return "bwd:" + seq_label.get(p.sequence_nr, "backward (unattributed)")
            p = p.cpu_parent
        return "other"

    ms: dict[tuple[str, str], float] = defaultdict(float)
    grid: dict[str, float] = defaultdict(float)
    for e in evs:
        lab = innermost(e)
        label_of[id(e)] = lab
        is_bwd = lab.startswith("bwd:")
        if not is_bwd and e.sequence_nr >= 0 and not e.name.startswith("#") and e.sequence_nr not in seq_label:
            seq_label[e.sequence_nr] = lab
    for e in evs:
        lab = label_of[id(e)]
        kind = "bwd" if lab.startswith("bwd:") else "fwd"
        ms[(lab[4:] if kind == "bwd" else lab, kind)] += e.self_cpu_time_total / 1000.0
        if "grid_sampler" in e.name.lower() or "GridSampler" in e.name:
            grid[kind] += e.self_cpu_time_total / 1000.0
    return dict(ms), dict(grid)


def profile_steps(trainer: Any, method: str, start_step: int, steps: int) -> StepProfile:
    """Profile ``steps`` training steps from ``start_step`` (CPU activities), grouped; milliseconds per step."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU]
    if torch.cuda.is_available() and str(trainer.device).startswith("cuda"):
        activities.append(ProfilerActivity.CUDA)
    with labelled(trainer), profile(activities=activities) as prof:
        for i in range(steps):
            with torch.autograd.profiler.record_function("#step"):
                train_step(trainer, start_step + i)
    ms, grid = _attribute(prof.events())
    per = {k: v / steps for k, v in ms.items()}
    # the top-level "#step" self time is Python work between labelled ranges (callbacks, the trainer's own code)
    if ("step", "fwd") in per:
        per[("callbacks / trainer", "fwd")] = per.pop(("step", "fwd"))
    return StepProfile(method, steps, per, {k: v / steps for k, v in grid.items()})


def time_steps(trainer: Any, start_step: int, steps: int, sync: Optional[Callable[[], None]] = None) -> list[float]:
    """Seconds of each of ``steps`` unprofiled training steps from ``start_step``."""
    out = []
    for i in range(steps):
        t0 = time.perf_counter()
        train_step(trainer, start_step + i)
        if sync is not None:
            sync()
        out.append(time.perf_counter() - t0)
    return out


def markdown_shares(profiles: list[StepProfile]) -> str:
    """The grouped table: one column per method, ms per step forward / backward and the share of the total."""
    head = "| share | " + " | ".join(p.method for p in profiles) + " |"
    lines = [head, "| --- |" + " --- |" * len(profiles)]
    shares = [p.shares() for p in profiles]
    for s in SHARES:
        cells = []
        for p, sh in zip(profiles, shares, strict=True):
            f, b = sh[s]["fwd"], sh[s]["bwd"]
            cells.append(f"{100 * (f + b) / max(p.total_ms, 1e-9):.0f}% ({f:.1f} + {b:.1f})")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    cells = []
    for p in profiles:
        g = p.grid_sample_ms
        tot = g.get("fwd", 0.0) + g.get("bwd", 0.0)
        cells.append(f"{100 * tot / max(p.total_ms, 1e-9):.0f}% ({g.get('fwd', 0.0):.1f} + {g.get('bwd', 0.0):.1f})")
    lines.append("| of which grid_sample ops (all owners) | " + " | ".join(cells) + " |")
    lines.append("| profiled ms / step | " + " | ".join(f"{p.total_ms:.1f}" for p in profiles) + " |")
    lines.append(
        "| unprofiled ms / step (median) | " + " | ".join(f"{p.unprofiled_ms_per_step:.1f}" for p in profiles) + " |"
    )
    return "\n".join(lines)


def markdown_fine(profile: StepProfile, top: int = 14) -> str:
    """The finest labels of one profile, largest first."""
    rows = defaultdict(lambda: [0.0, 0.0])
    for (label, kind), ms in profile.ms.items():
        rows[label][0 if kind == "fwd" else 1] += ms
    ordered = sorted(rows.items(), key=lambda kv: -(kv[1][0] + kv[1][1]))[:top]
    lines = [f"| {profile.method}: label | fwd ms | bwd ms | share |", "| --- | --- | --- | --- |"]
    for label, (f, b) in ordered:
        lines.append(f"| {label} | {f:.1f} | {b:.1f} | {100 * (f + b) / max(profile.total_ms, 1e-9):.0f}% |")
    return "\n".join(lines)
