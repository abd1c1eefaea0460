"""The one training loop of both diffusion priors (``prob3d-train-cube-prior``, ``prob3d-train-latent-prior``).

A prior supplies its network (a :class:`~prob3d_plugins.common.diffusion_prior.DiffusionPrior`) and its data (a
``loss(step, seed, net)`` callable that draws step ``step``'s batch and returns the diffusion loss, evaluating the
network through ``net``); :class:`PriorTrainer` does the rest:

- Adam at ``lr`` (a resumed run takes the learning rate given now);
- the steps, each seeded from ``(seed, rank, step)`` (:func:`step_seed`; torch's global generator too), so a resumed
  run continues exactly as an uninterrupted one would;
- several processes: with ``WORLD_SIZE > 1`` (``torchrun``) :func:`init_distributed` joins the process group (NCCL
  on CUDA, Gloo on the CPU) and the network is wrapped in ``DistributedDataParallel``; the loss is averaged over the
  ranks when logged, rank 0 alone writes files, and an optional time limit stops every rank at the same step;
- the loss every ``log_every`` steps (progress bar; TensorBoard under ``tb_dir`` when given), an optional
  ``evaluate(step, writer)`` every ``eval_every`` steps on rank 0;
- ``latest.pt`` every ``checkpoint_every`` steps and at the end: the prior's single-file weights dict (meta:
  ``step``, ``train_seconds``, ``loss``, ``metrics``) plus the optimiser state, written atomically; ``resume``
  reads it back.

There is no EMA of the weights (neither prior uses one).
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
from torch import Tensor, nn

from prob3d_plugins.common.diffusion_prior import DiffusionPrior
from prob3d_plugins.common.files import CheckpointError, atomic_save
from prob3d_plugins.common.progress import progress_bar

__all__ = [
    "LATEST",
    "DistributedEnv",
    "PriorTrainer",
    "TrainResult",
    "distributed_env",
    "finish_distributed",
    "init_distributed",
    "state_hash",
    "step_seed",
]

LATEST = "latest.pt"
"""The resumable training checkpoint in a run folder."""

LossFn = Callable[[int, int, nn.Module], Tensor]
"""``loss(step, seed, net)``: the diffusion loss of step ``step``'s batch, drawn from ``seed``, through ``net``."""


@dataclass(frozen=True)
class DistributedEnv:
    """This process's place in a ``torchrun`` launch (one process: rank 0 of 1)."""

    rank: int = 0
    """Global rank."""
    world: int = 1
    """Number of processes."""
    local_rank: int = 0
    """Rank on this machine (the CUDA device index)."""


def distributed_env() -> DistributedEnv:
    """The ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` that ``torchrun`` sets (one process without them)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistributedEnv()
    return DistributedEnv(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


def init_distributed(env: DistributedEnv, device: torch.device) -> None:
    """Join the process group when there are several processes (NCCL on CUDA, Gloo on the CPU)."""
    if env.world <= 1:
        return
    import torch.distributed as dist

    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)


def finish_distributed(env: DistributedEnv) -> None:
    """Wait for every rank and leave the process group (nothing with one process)."""
    if env.world <= 1:
        return
    import torch.distributed as dist

    dist.barrier()
    dist.destroy_process_group()


def state_hash(module: nn.Module) -> str:
    """SHA-256 of a module's state (keys and tensor bytes, in key order)."""
    h = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def step_seed(seed: int, rank: int, step: int, salt: int) -> int:
    """The seed of every random draw of step ``step`` on rank ``rank`` (``salt`` tells the priors apart)."""
    return int(np.random.SeedSequence([seed, rank, step, salt]).generate_state(1, dtype=np.uint64)[0] >> 1)


@dataclass
class TrainResult:
    """Where a :meth:`PriorTrainer.run` ended."""

    step: int
    """Optimiser steps taken in all (including those before a resume)."""
    train_seconds: float
    """Training time in all, without the time before a resume's start."""
    loss: float
    """The last logged loss (averaged over the ranks)."""
    metrics: dict = field(default_factory=dict)
    """The last validation metrics (empty without ``evaluate``)."""


@dataclass
class PriorTrainer:
    """The training loop of a diffusion prior (see the module docstring)."""

    prior: DiffusionPrior
    """The prior to train (moved to ``device``)."""
    loss: LossFn
    """The prior's data and loss: ``loss(step, seed, net)``."""
    output_dir: Path
    """Run folder (``latest.pt``, ``tb/``)."""
    steps: int
    """Total optimiser steps (a resumed run continues up to this)."""
    lr: float
    """Adam learning rate."""
    seed: int
    """Seed of the per-step draws."""
    seed_salt: int
    """Fourth word of :func:`step_seed` (kept per prior so its runs stay reproducible)."""
    checkpoint_every: int
    """Write ``latest.pt`` every this many steps (and at the end)."""
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    """Torch device of this process."""
    env: DistributedEnv = field(default_factory=DistributedEnv)
    """This process's rank and the number of processes."""
    log_every: int = 1
    """Log the loss every this many steps (and at the end)."""
    evaluate: Optional[Callable[[int, Any], dict]] = None
    """``evaluate(step, writer)`` on rank 0 every ``eval_every`` steps and at the end; returns the metrics."""
    eval_every: int = 0
    """Validation interval (0: only at the end, when ``evaluate`` is given)."""
    throughput_key: Optional[str] = None
    """Metric that records the training examples per second at each validation (e.g. ``train_cubes_per_second``)."""
    examples_per_step: int = 1
    """Examples per step and process (for ``throughput_key``)."""
    max_minutes: Optional[float] = None
    """Also stop after this much training time in this invocation (every rank at the same step)."""
    tb_dir: Optional[Path] = None
    """TensorBoard log folder (None: no TensorBoard)."""
    progress: bool = True
    """Show a progress bar (rank 0)."""
    label: str = "training"
    """Label of the progress bar."""
    on_checkpoint: Optional[Callable[[TrainResult], None]] = None
    """Called on rank 0 after each ``latest.pt`` (e.g. to update the run record)."""
    start_step: int = 0
    """Step to start from (set by :meth:`resume`, or by a caller that starts from saved weights)."""
    start_seconds: float = 0.0
    """Training seconds before ``start_step``."""
    metrics: dict = field(default_factory=dict)
    """Validation metrics before ``start_step`` (a resumed run's)."""

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        self.prior.to(self.device)
        self.optimizer = torch.optim.Adam(self.prior.parameters(), lr=self.lr)

    @property
    def is_main(self) -> bool:
        """Whether this process writes files (rank 0)."""
        return self.env.rank == 0

    def resume(self, path: Optional[Path] = None, mismatch: str = "another prior configuration") -> dict:
        """Continue from ``latest.pt`` (or ``path``): weights, optimiser state (at the learning rate given now),
        step, training seconds and metrics; returns its meta data. A checkpoint of another configuration is a
        :class:`CheckpointError` ("``path`` was written for ``mismatch``")."""
        path = Path(path) if path is not None else self.output_dir / LATEST
        state = self.prior.read_weights(path)
        if state["config"] != self.prior.config_dict():
            raise CheckpointError(f"{path} was written for {mismatch}")
        if "optimizer" not in state:
            raise CheckpointError(f"{path} is a prior, not a training checkpoint (it has no optimiser state)")
        self.prior.load_state_dict(state["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])  # moves the state to the parameters' device
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        meta = dict(state.get("meta", {}))
        self.start_step = int(meta["step"])
        self.start_seconds = float(meta.get("train_seconds", 0.0))
        self.metrics = dict(meta.get("metrics", {}))
        return meta

    def checkpoint(self, result: TrainResult) -> Path:
        """Write ``latest.pt`` (weights, meta data and optimiser state), atomically."""
        meta = {"step": result.step, "train_seconds": result.train_seconds, "loss": result.loss}
        meta["metrics"] = dict(result.metrics)
        state = {**self.prior.weights(meta), "optimizer": self.optimizer.state_dict()}
        return atomic_save(state, self.output_dir / LATEST)

    def _wrapped(self) -> nn.Module:
        if self.env.world <= 1:
            return self.prior
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(self.prior, device_ids=ids)

    def run(self) -> TrainResult:
        """Train from ``start_step`` to ``steps`` (or the time limit); returns where it ended."""
        import torch.distributed as dist

        net = self._wrapped()
        world = self.env.world
        writer = None
        if self.is_main and self.tb_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(self.tb_dir))
        step = self.start_step
        result = TrainResult(step, self.start_seconds, float("nan"), dict(self.metrics))
        started = time.perf_counter()
        busy = 0.0  # seconds spent making batches and taking optimiser steps (no validation or checkpoints)
        try:
            with progress_bar(self.progress and self.is_main, label=self.label) as bar:
                task = bar.add_task("", total=self.steps, completed=step)
                while step < self.steps:
                    tick = time.perf_counter()
                    seed = step_seed(self.seed, self.env.rank, step, self.seed_salt)
                    torch.manual_seed(seed)
                    self.prior.train()
                    loss = self.loss(step, seed, net)
                    self.optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    self.optimizer.step()
                    busy += time.perf_counter() - tick
                    step += 1
                    last = step == self.steps
                    if self.max_minutes is not None:
                        stop = torch.tensor(float(time.perf_counter() - started > 60 * self.max_minutes))
                        if world > 1:
                            dist.all_reduce(stop, op=dist.ReduceOp.MAX)  # every rank stops at the same step
                        last = last or bool(stop)
                    if step % self.log_every == 0 or last:
                        value = loss.detach()
                        if world > 1:
                            dist.all_reduce(value)
                            value = value / world
                        result.loss = float(value)
                        if writer is not None:
                            writer.add_scalar("train/loss", result.loss, step)
                        bar.update(task, description=f"loss {result.loss:.4f}")
                    bar.advance(task)
                    result.step = step
                    result.train_seconds = self.start_seconds + time.perf_counter() - started
                    if not self.is_main:
                        if last:
                            break
                        continue
                    if self.evaluate is not None and ((self.eval_every and step % self.eval_every == 0) or last):
                        result.metrics = dict(self.evaluate(step, writer))
                        if self.throughput_key:
                            done = (step - self.start_step) * self.examples_per_step * world
                            result.metrics[self.throughput_key] = done / max(busy, 1e-9)
                    if step % self.checkpoint_every == 0 or last:
                        self.checkpoint(result)
                        if self.on_checkpoint is not None:
                            self.on_checkpoint(result)
                    if last:
                        break
        finally:
            if writer is not None:
                writer.close()
        result.train_seconds = self.start_seconds + time.perf_counter() - started
        return result

    def write_state_hash(self) -> Path:
        """Write ``state_hash_rank{r}.txt`` (SHA-256 of this rank's weights) into the run folder (diagnostics)."""
        self.output_dir.mkdir(parents=True, exist_ok=True)
        path = self.output_dir / f"state_hash_rank{self.env.rank}.txt"
        path.write_text(state_hash(self.prior) + "\n")
        return path
