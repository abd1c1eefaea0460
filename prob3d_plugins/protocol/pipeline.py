"""A VanillaPipeline whose ``ns-eval`` reports the two-video protocol metrics on ``nerfbusters-data``.

On any other data parser it behaves exactly as nerfstudio's VanillaPipeline. The metric code is the one that
``prob3d-eval-protocol`` runs for any nerfstudio method (:func:`prob3d_plugins.protocol.evaluate.evaluate_pipeline`),
so the two commands agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Type

from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils import profiler

from prob3d_plugins.protocol.evaluate import evaluate_pipeline, ns_eval_results


def uses_two_video_protocol(pipeline: VanillaPipeline) -> bool:
    """True when the pipeline's evaluation split comes from the ``nerfbusters-data`` parser."""
    dataset = getattr(pipeline.datamanager, "eval_dataset", None)
    return dataset is not None and "two_video_protocol" in (getattr(dataset, "metadata", None) or {})


@dataclass
class ProtocolPipelineConfig(VanillaPipelineConfig):
    """Config of :class:`ProtocolPipeline`."""

    _target: Type = field(default_factory=lambda: ProtocolPipeline)
    """Target class to instantiate."""
    eval_save_arrays: bool = True
    """With ``ns-eval --render-output-path DIR`` on ``nerfbusters-data``: besides the PNGs (``DIR/eval_<key>_<i>.png``,
    as nerfstudio writes), also save each image's arrays (render, GT, visibility, mask, depths) to
    ``DIR/protocol_renders/<frame>.npz``, which ``prob3d-eval-table --panels`` draws."""


class ProtocolPipeline(VanillaPipeline):
    """VanillaPipeline + the two-video protocol in ``get_average_eval_image_metrics`` (``ns-eval``)."""

    config: ProtocolPipelineConfig

    @profiler.time_function
    def get_average_eval_image_metrics(
        self, step: Optional[int] = None, output_path: Optional[Path] = None, get_std: bool = False
    ) -> dict[str, float]:
        """Protocol metrics on ``nerfbusters-data`` (PNGs, and the per-image arrays if ``eval_save_arrays``, under
        ``output_path``), else nerfstudio's."""
        if uses_two_video_protocol(self):
            save_arrays = getattr(self.config, "eval_save_arrays", True)
            results = evaluate_pipeline(self, output_path=output_path, get_std=get_std, save_arrays=save_arrays)
            # the Trainer passes its step and logs floats (NaN included); ns-eval passes no step and writes JSON
            return results if step is not None else ns_eval_results(results)
        return super().get_average_eval_image_metrics(step, output_path, get_std)
