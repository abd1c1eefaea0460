"""Benchmarks of the two-video protocol.

- ``visibility``: frustum-count throughput (point x camera tests per second) and peak memory at the issue's size,
  300 training cameras x 150 evaluation images at 960x540 (``--images`` to run fewer; the rate is per test);
- ``occlusion``: how much the occlusion-aware visibility differs from the paper's frustum-only test on toy scenes;
- ``eval-time``: seconds per evaluation image of the protocol (``ns-eval`` on our pipeline) next to nerfstudio's
  own ``get_average_eval_image_metrics`` on the same trained pipeline (``--load-config`` of a run on
  ``nerfbusters-data``).

Examples::

    python benchmarks/protocol_benchmark.py visibility --images 150
    python benchmarks/protocol_benchmark.py occlusion --data data/demo
    python benchmarks/protocol_benchmark.py eval-time --load-config outputs/demo/kplanes-small/x/config.yml
"""

from __future__ import annotations

import json
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Union

import torch
import tyro

from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _orbit(count: int, radius: float, width: int, height: int, elevation: float) -> FrustumCameras:
    """``count`` cameras on a circle looking at the origin (OpenGL axes)."""
    az = torch.linspace(0, 2 * torch.pi, count + 1)[:-1]
    eye = torch.stack([radius * torch.cos(az), radius * torch.sin(az), torch.full_like(az, radius * elevation)], dim=-1)
    forward = torch.nn.functional.normalize(-eye, dim=-1)
    right = torch.nn.functional.normalize(
        torch.cross(forward, torch.tensor([0.0, 0, 1]).expand_as(forward), dim=-1), dim=-1
    )
    up = torch.cross(right, forward, dim=-1)
    c2w = torch.stack([right, up, -forward, eye], dim=-1)
    f = 0.8 * width
    return FrustumCameras.from_c2w(c2w, f, f, width / 2, height / 2, width, height)


@dataclass
class Visibility:
    """Throughput and peak memory of the frustum counts."""

    cameras: int = 300
    """Training cameras."""
    images: int = 150
    """Evaluation images (each gives width x height points)."""
    width: int = 960
    """Image width (540p: 960x540)."""
    height: int = 540
    """Image height."""
    device: str = "cpu"
    """Device to run on."""


@dataclass
class Occlusion:
    """Frustum-only vs occlusion-aware visibility on a toy scene."""

    data: Path = Path("data/demo")
    """A ``prob3d-make-scene static`` scene."""


@dataclass
class EvalTime:
    """Seconds per evaluation image, protocol vs nerfstudio's plain evaluation, on one trained run."""

    load_config: Path = Path("outputs/demo/kplanes-small/main/config.yml")
    """A run trained with ``nerfbusters-data``."""


Command = Union[
    Annotated[Visibility, tyro.conf.subcommand("visibility")],
    Annotated[Occlusion, tyro.conf.subcommand("occlusion")],
    Annotated[EvalTime, tyro.conf.subcommand("eval-time")],
]


def run_visibility(cfg: Visibility) -> dict:
    """Count visibility of ``images`` full-resolution point sets (points on a sphere the cameras look at)."""
    cams = _orbit(cfg.cameras, 3.0, cfg.width, cfg.height, 0.3).to(cfg.device)
    gen = torch.Generator().manual_seed(0)
    seconds, tests, visible = 0.0, 0, 0.0
    for _ in range(cfg.images):
        points = torch.nn.functional.normalize(torch.randn(cfg.height * cfg.width, 3, generator=gen), dim=-1)
        points = points.to(cfg.device)
        start = time.perf_counter()
        counts = frustum_visibility_counts(points, cams)
        if cfg.device.startswith("cuda"):
            torch.cuda.synchronize()
        seconds += time.perf_counter() - start
        tests += points.shape[0] * len(cams)
        visible += float((counts > 0).float().mean())
    result = {
        "cameras": cfg.cameras,
        "images": cfg.images,
        "resolution": f"{cfg.width}x{cfg.height}",
        "tests": tests,
        "seconds": round(seconds, 2),
        "tests_per_second": tests / seconds,
        "peak_rss_gb": round(_peak_rss_gb(), 3),
        "visible_fraction": visible / cfg.images,
    }
    if cfg.device.startswith("cuda"):
        result["peak_cuda_gb"] = torch.cuda.max_memory_allocated() / 1024**3
    return result


def run_occlusion(cfg: Occlusion) -> dict:
    """Visible fraction and mean count per evaluation pixel, both tests, and the share of pixels that change."""
    from nerfstudio.data.datasets.base_dataset import InputDataset

    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
    from prob3d_plugins.protocol.evaluate import ProtocolEvaluator

    rows = {}
    for occlusion in (False, True):
        parser = NerfbustersDataParserConfig(data=cfg.data, occlusion_aware_visibility=occlusion).setup()
        evaluator = ProtocolEvaluator(InputDataset(parser.get_dataparser_outputs("test")), "cpu", use_lpips=False)
        rows[occlusion] = [evaluator.ground_truth(i)["visibility"] for i in range(len(evaluator.dataset))]
    frustum, occl = torch.stack(rows[False]), torch.stack(rows[True])
    return {
        "data": str(cfg.data),
        "eval_pixels": int(frustum.numel()),
        "visible_frustum": float((frustum >= 1).float().mean()),
        "visible_occlusion_aware": float((occl >= 1).float().mean()),
        "mean_count_frustum": float(frustum.float().mean()),
        "mean_count_occlusion_aware": float(occl.float().mean()),
        "pixels_visible_only_without_occlusion_test": float(((frustum >= 1) & (occl < 1)).float().mean()),
    }


def run_eval_time(cfg: EvalTime) -> dict:
    """Per-image seconds of our protocol and of nerfstudio's evaluation on the same pipeline."""
    from nerfstudio.pipelines.base_pipeline import VanillaPipeline
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.protocol.evaluate import evaluate_pipeline

    _, pipeline, _, _ = eval_setup(cfg.load_config, test_mode="test")
    count = len(pipeline.datamanager.eval_dataset)
    start = time.perf_counter()
    evaluate_pipeline(pipeline, get_std=True)
    protocol = (time.perf_counter() - start) / count
    start = time.perf_counter()
    VanillaPipeline.get_average_eval_image_metrics(pipeline, get_std=True)
    plain = (time.perf_counter() - start) / count
    return {
        "images": count,
        "protocol_s_per_image": protocol,
        "nerfstudio_s_per_image": plain,
        "ratio": protocol / plain,
    }


def main(command: Optional[Command] = None) -> None:
    """Run one benchmark and print its JSON."""
    cfg = command if command is not None else tyro.cli(Command)  # type: ignore[arg-type]
    if isinstance(cfg, Visibility):
        result = run_visibility(cfg)
    elif isinstance(cfg, Occlusion):
        result = run_occlusion(cfg)
    else:
        result = run_eval_time(cfg)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
