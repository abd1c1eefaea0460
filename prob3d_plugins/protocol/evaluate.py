"""The two-video evaluation of a trained nerfstudio pipeline (thesis sec. 5.5), shared by ``ns-eval`` (our
:class:`~prob3d_plugins.protocol.pipeline.ProtocolPipeline`) and ``prob3d-eval-protocol`` (any method:
:func:`evaluate_run`, its settings :class:`EvalProtocolArgs`).

For every image of the evaluation video it renders the model at the evaluation camera, loads the ground truth the
``nerfbusters-data`` parser listed (exact for toy scenes, else the pseudo-ground truth of ``prob3d-pseudo-gt``),
brings it into the parser's frame, computes (or loads) the visibility counts, and calls
:func:`prob3d_plugins.protocol.metrics.image_metrics`.

Conventions:
- GT depth is z-depth in the dataset's units; it becomes a ray distance in normalised units as
  ``z * s * |d_cam|`` (``d_cam`` the camera-space ray with z = -1, nerfstudio's ``directions_norm``). GT normals, in
  the world of ``transforms.json``, are rotated by ``R``. ``s`` and ``R`` are the parser's ``gt_scale`` and
  ``gt_rotation``: ``dataparser_scale`` and ``dataparser_transform[:3, :3]`` with the file's ``applied_transform``
  / ``applied_scale`` taken out (nerfstudio folds these COLMAP-to-file maps in; they are the identity for toy
  scenes, not for ``colmap_to_json`` output).
- Model depth: the ``depth`` output, a distance along the (unit) ray for nerfstudio's ray-marched models (nerfacto
  renders the median depth, our K-Planes the expected depth); Gaussian splatting renders camera z-depth, which is
  converted (see :data:`Z_DEPTH_MODELS`). One coverage rule for every model: where the model's ``accumulation`` is
  below 0.5 its depth is taken as far (infinite), which is what nerfacto's median depth does on an empty ray (the
  released protocol's depth); an expected depth divided by accumulation would otherwise put empty rays inside the
  threshold and count them as covered.
- Model normals: the ``normals`` output in nerfstudio's shaded convention ``(n + 1) / 2`` (nerfacto with
  ``--pipeline.model.predict-normals True``); models without it get normals from their depth map (cross product of
  the back-projected neighbours, facing the camera).
- Visibility of a pixel: the frustum count of its GT point against the training-video cameras
  (:func:`prob3d_plugins.protocol.visibility.frustum_visibility_counts`); pixels without GT surface are not visible.
- ``downscale_factor`` f > 1 evaluates at 1/f resolution, as the released renders (``--downscale-factor 2``): the
  evaluation cameras are rescaled and rendered at that size; GT colours and normals are f x f block means, GT depth the
  block mean of z where the whole block has a surface (else no surface), and visibility is recounted from those points.
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from time import time
from typing import Any, Callable, Literal, Optional

import kornia
import numpy as np
import torch
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from prob3d_plugins.common import compat
from prob3d_plugins.common.errors import ConfigError, TwoVideoDataError
from prob3d_plugins.common.files import atomic_write_json, save_png
from prob3d_plugins.common.progress import progress_bar
from prob3d_plugins.common.runs import load_run
from prob3d_plugins.protocol import metrics as protocol_metrics
from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts

Z_DEPTH_MODELS = ("SplatfactoModel",)
"""Model classes (and subclasses) whose ``depth`` output is camera z-depth instead of a distance along the ray."""
RENDERS_DIR_NAME = "protocol_renders"
"""Sub-folder of an ``ns-eval --render-output-path`` / ``prob3d-eval-protocol --render-output-path`` folder with per-image data."""


def spatial_lpips(device: torch.device | str) -> Optional[Callable[[Tensor, Tensor], Tensor]]:
    """A spatial AlexNet-LPIPS map function, or None (with the foundation's one warning) when the backbone weights
    are not on disk."""
    if not compat.lpips_available("alex"):
        compat.offline_lpips(net_type="alex", normalize=True)  # warns once, naming the file to provide
        return None
    metric = compat.offline_lpips(net_type="alex", normalize=True).to(device)
    net = metric.net
    net.spatial = True

    def fn(a: Tensor, b: Tensor) -> Tensor:
        with torch.no_grad():
            return net(a, b, normalize=True)

    return fn


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path)
    except Exception as err:
        raise TwoVideoDataError(f"{path}: cannot read ({err})") from err


def depth_normals(depth: Tensor, origins: Tensor, directions: Tensor) -> Tensor:
    """(H, W, 3) unit normals of a ray-distance depth map, facing the camera (zero where undefined): the cross product
    of the central differences (kornia's ``spatial_gradient``, mode ``diff``, replicated border) of the back-projected
    points along the rows and the columns."""
    pts = origins + directions * depth
    # Not kornia.geometry.depth.depth_to_normals: it back-projects through pinhole intrinsics (no distortion, pixel
    # centres on integers) and differentiates with a Sobel filter; these points come from the camera's own rays.
    grad = kornia.filters.spatial_gradient(pts.permute(2, 0, 1)[None], mode="diff", normalized=False)[0]
    dx, dy = grad[:, 0].permute(1, 2, 0), grad[:, 1].permute(1, 2, 0)  # (H, W, 3) each
    n = torch.nn.functional.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    flip = (n * directions).sum(dim=-1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def camera_rays(cameras: Any, index: int) -> tuple[Tensor, Tensor, Tensor]:
    """(H, W, 3) origins and unit directions, and (H, W, 1) ``directions_norm`` of one camera, on the CPU."""
    rays = cameras[index : index + 1].generate_rays(camera_indices=0, keep_shape=True)
    return rays.origins.float(), rays.directions.float(), rays.metadata["directions_norm"].float()


EMPTY_ACCUMULATION = 0.5
"""Rays whose accumulation is below this have no surface: their depth is far (the median-depth rule)."""


def model_geometry(
    outputs: dict[str, Tensor],
    origins: Tensor,
    directions: Tensor,
    directions_norm: Tensor,
    z_depth: bool,
    empty_as_far: bool = True,
) -> tuple[Tensor, Tensor]:
    """A model's ray-distance depth (H, W, 1) and unit normals (H, W, 3) from its outputs (see the module docstring).

    With ``empty_as_far`` (the protocol's rule for every model) the depth is infinite where ``accumulation`` < 0.5.
    """
    if "depth" not in outputs:
        raise TwoVideoDataError("the model renders no 'depth' output; the protocol needs depth")
    depth = outputs["depth"].detach().float().cpu().reshape(directions_norm.shape)
    if z_depth:
        depth = depth * directions_norm
    if "normals" in outputs and outputs["normals"].shape[-1] == 3:
        normals = torch.nn.functional.normalize(outputs["normals"].detach().float().cpu() * 2.0 - 1.0, dim=-1)
    else:
        normals = depth_normals(depth, origins, directions)
    if empty_as_far and "accumulation" in outputs:
        acc = outputs["accumulation"].detach().float().cpu().reshape(directions_norm.shape)
        depth = torch.where(acc < EMPTY_ACCUMULATION, torch.full_like(depth, math.inf), depth)
    return depth, normals


def block_mean(x: Tensor, factor: int) -> Tensor:
    """(H // f, W // f, C) means of f x f blocks of a (H, W, C) map (the bottom/right remainder is dropped)."""
    if factor == 1:
        return x
    h, w = x.shape[0] // factor, x.shape[1] // factor
    x = x[: h * factor, : w * factor]
    return x.reshape(h, factor, w, factor, -1).mean(dim=(1, 3))


def downscale_z(z: Tensor, factor: int) -> Tensor:
    """Block means of a (H, W, 1) z-depth map, 0 (no surface) where any pixel of the block has none."""
    if factor == 1:
        return z
    full = block_mean((z > 0).float(), factor) == 1.0
    return torch.where(full, block_mean(z, factor), torch.zeros(()))


class ProtocolEvaluator:
    """Ground truth, visibility and metrics for the evaluation images of one ``nerfbusters-data`` dataset."""

    def __init__(
        self, eval_dataset: Any, device: torch.device | str, use_lpips: bool = True, downscale_factor: int = 1
    ) -> None:
        if int(downscale_factor) < 1:
            raise TwoVideoDataError(f"downscale factor must be >= 1, got {downscale_factor}")
        self.downscale_factor = int(downscale_factor)
        meta = getattr(eval_dataset, "metadata", {}) or {}
        if "two_video_protocol" not in meta:
            raise TwoVideoDataError(
                "this model was not trained with the nerfbusters-data parser: its evaluation split has no two-video "
                "ground truth (train with `ns-train <method> ... nerfbusters-data --data DIR`)"
            )
        self.meta = meta["two_video_protocol"]
        if self.meta.get("source") is None:
            raise TwoVideoDataError(
                "the evaluation video has no ground truth: run `prob3d-pseudo-gt` on the dataset first"
            )
        self.dataset = eval_dataset
        self.device = torch.device(device)
        # GT depth/normals live in the dataset's frame (``transforms.json``'s world): the parser gives its map to ours
        self.scale = float(self.meta["gt_scale"])
        self.rotation = self.meta["gt_rotation"].float()
        self.threshold = float(self.meta["depth_threshold"])
        self.min_views = int(self.meta["min_views"])
        self.lpips = spatial_lpips(self.device) if use_lpips else None
        train_depths = None
        if self.meta.get("occlusion_aware"):
            train_depths = [
                torch.from_numpy(_load_npy(p).astype(np.float32)).squeeze(-1) * self.scale
                for p in self.meta["training_depth_filenames"]
            ]
        self.training_cameras = FrustumCameras.from_cameras(self.meta["training_cameras"], train_depths)

    def camera(self, index: int) -> Any:
        """Evaluation camera ``index`` (1, ...) at the evaluation resolution (a copy)."""
        camera = copy.deepcopy(self.dataset.cameras[index : index + 1])
        if self.downscale_factor > 1:
            camera.rescale_output_resolution(1.0 / self.downscale_factor)
        return camera

    def ground_truth(self, index: int) -> dict[str, Tensor]:
        """GT depth (ray distance, normalised units), normals (parser frame), points and visibility of an image."""
        f = self.downscale_factor
        full_origins, _, _ = camera_rays(self.dataset.cameras, index)
        origins, directions, norm = camera_rays(self.camera(index), 0)
        z = torch.from_numpy(_load_npy(self.meta["depth_filenames"][index]).astype(np.float32))
        z = downscale_z(z.reshape(full_origins.shape[0], full_origins.shape[1], 1), f)[
            : origins.shape[0], : origins.shape[1]
        ]
        depth = z * self.scale * norm
        normals = torch.from_numpy(_load_npy(self.meta["normal_filenames"][index]).astype(np.float32))
        normals = block_mean(normals.reshape(full_origins.shape), f)[: origins.shape[0], : origins.shape[1]]
        normals = torch.nn.functional.normalize(normals, dim=-1) @ self.rotation.T
        surface = z[..., 0] > 0
        vis_files = self.meta.get("visibility_filenames")
        if vis_files and f == 1:
            visibility = torch.from_numpy(_load_npy(vis_files[index]).astype(np.int32)).reshape(surface.shape)
        else:
            points = origins + directions * depth
            visibility = frustum_visibility_counts(
                points.to(self.device), self.training_cameras, occlusion=bool(self.meta.get("occlusion_aware"))
            ).cpu()
        visibility = torch.where(surface, visibility, torch.zeros_like(visibility))
        return {
            "depth": depth,
            "normals": normals,
            "visibility": visibility,
            "origins": origins,
            "directions": directions,
            "directions_norm": norm,
        }

    def evaluate_image(
        self, index: int, outputs: dict[str, Tensor], gt_rgb: Tensor, z_depth: bool = False
    ) -> tuple[dict[str, float], dict[str, np.ndarray]]:
        """Metrics of one rendered evaluation image, and the arrays for a panel."""
        gt = self.ground_truth(index)
        rgb = outputs["rgb"].detach().float().cpu()[..., :3]
        gt_rgb = block_mean(gt_rgb.detach().float().cpu()[..., :3], self.downscale_factor)
        if gt_rgb.shape[:2] != gt["depth"].shape[:2]:
            raise TwoVideoDataError(
                f"{self.meta['depth_filenames'][index]}: ground truth is {tuple(gt['depth'].shape[:2])}, "
                f"image is {tuple(gt_rgb.shape[:2])}"
            )
        depth, normals = model_geometry(outputs, gt["origins"], gt["directions"], gt["directions_norm"], z_depth)
        metrics, mask = protocol_metrics.image_metrics(
            rgb,
            depth,
            normals,
            gt_rgb,
            gt["depth"],
            gt["normals"],
            gt["visibility"],
            threshold=self.threshold,
            min_views=self.min_views,
            spatial_lpips=None if self.lpips is None else lambda a, b: self.lpips(a.to(self.device), b.to(self.device)),
        )
        arrays = {
            "rgb": (rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8),
            "gt_rgb": (gt_rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8),
            "visibility": gt["visibility"].numpy().astype(np.uint16),
            "mask": mask.numpy(),
            "depth": depth[..., 0].numpy().astype(np.float32),
            "gt_depth": gt["depth"][..., 0].numpy().astype(np.float32),
        }
        return metrics, arrays


IMAGE_PREFIX = "eval"
"""Prefix of the PNGs under ``--render-output-path``: ``eval_<key>_<index:04d>.png``, as nerfstudio's
``VanillaPipeline.get_average_image_metrics`` names them."""


def protocol_images(arrays: dict[str, np.ndarray], accumulation: Optional[Tensor] = None) -> dict[str, np.ndarray]:
    """The per-image pictures ``ns-eval --render-output-path`` writes, from :meth:`ProtocolEvaluator.evaluate_image`'s
    arrays: ``img`` (GT | render, nerfstudio's order), ``depth`` (GT | model on one turbo scale from the GT's nearest to
    farthest surface; black: no surface), ``visibility`` (training views seeing each pixel, 0 = black), ``mask`` (the
    pixels the metrics count) and, when the model renders it, ``accumulation``. Values are floats in [0, 1], [H, W, 3].
    """
    from nerfstudio.utils import colormaps

    images: dict[str, np.ndarray] = {
        "img": np.concatenate([arrays["gt_rgb"], arrays["rgb"]], axis=1).astype(np.float32) / 255.0
    }
    gt_depth, depth = arrays["gt_depth"], arrays["depth"]
    surface = np.isfinite(gt_depth) & (gt_depth > 0)
    near = float(gt_depth[surface].min()) if surface.any() else 0.0
    far = float(gt_depth[surface].max()) if surface.any() else 1.0
    far = far if far > near else near + 1.0

    def coloured_depth(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
        d = torch.from_numpy(np.where(valid, d, far).astype(np.float32))[..., None].clamp(near, far)
        rgb = colormaps.apply_depth_colormap(d, near_plane=near, far_plane=far).numpy()
        return np.where(valid[..., None], rgb, 0.0)

    model_valid = np.isfinite(depth) & (depth > 0)
    images["depth"] = np.concatenate([coloured_depth(gt_depth, surface), coloured_depth(depth, model_valid)], axis=1)
    vis = torch.from_numpy(arrays["visibility"].astype(np.float32))[..., None]
    vis_rgb = colormaps.apply_colormap(vis / max(float(vis.max()), 1.0), colormaps.ColormapOptions("viridis"))
    images["visibility"] = np.where(arrays["visibility"][..., None] > 0, vis_rgb.numpy(), 0.0)
    images["mask"] = np.repeat(arrays["mask"].astype(np.float32)[..., None], 3, axis=-1)
    if accumulation is not None:
        acc = accumulation.detach().float().cpu().reshape(*arrays["mask"].shape, 1).clamp(0, 1)
        images["accumulation"] = colormaps.apply_colormap(acc, colormaps.ColormapOptions("gray")).numpy()
    return images


def is_z_depth_model(model: Any) -> bool:
    """True for models whose ``depth`` output is camera z-depth (see :data:`Z_DEPTH_MODELS`)."""
    return any(cls.__name__ in Z_DEPTH_MODELS for cls in type(model).__mro__)


@torch.no_grad()
def evaluate_pipeline(
    pipeline: Any,
    output_path: Optional[Path] = None,
    get_std: bool = True,
    use_lpips: bool = True,
    downscale_factor: int = 1,
    save_images: bool = True,
    save_arrays: bool = True,
) -> dict[str, float]:
    """Protocol metrics of a trained pipeline over the evaluation video, in ``ns-eval``'s layout.

    Renders every evaluation camera with ``pipeline.model.get_outputs_for_camera`` (at 1/``downscale_factor``
    resolution; the released renders use 2). When ``output_path`` is given (``ns-eval --render-output-path``), it
    writes, as nerfstudio does, PNGs ``output_path/eval_<key>_<index:04d>.png`` for each picture of
    :func:`protocol_images` (``save_images``), and the per-image arrays (render, GT, visibility, mask, depths) to
    ``output_path/protocol_renders/<frame>.npz`` for ``prob3d-eval-table --panels`` (``save_arrays``).
    """
    datamanager = pipeline.datamanager
    dataset = datamanager.eval_dataset
    evaluator = ProtocolEvaluator(dataset, pipeline.device, use_lpips=use_lpips, downscale_factor=downscale_factor)
    z_depth = is_z_depth_model(pipeline.model)
    renders = None
    if output_path is not None:
        Path(output_path).mkdir(parents=True, exist_ok=True)
        if save_arrays:
            renders = Path(output_path) / RENDERS_DIR_NAME
            renders.mkdir(parents=True, exist_ok=True)
    was_training = pipeline.training
    pipeline.eval()
    per_image: list[dict[str, float]] = []
    loader = datamanager.fixed_indices_eval_dataloader
    with (
        progress_bar(transient=True) as progress,
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore", UserWarning)
        task = progress.add_task("[green]Two-video protocol...", total=len(loader))
        for count, (camera, batch) in enumerate(loader):
            index = int(batch["image_idx"])
            if evaluator.downscale_factor > 1:
                camera = evaluator.camera(index).to(pipeline.device)
            start = time()
            outputs = pipeline.model.get_outputs_for_camera(camera=camera)
            seconds = time() - start
            metrics, arrays = evaluator.evaluate_image(index, outputs, batch["image"], z_depth=z_depth)
            rays = int(camera.height.reshape(-1)[0]) * int(camera.width.reshape(-1)[0])
            metrics["num_rays_per_sec"] = rays / max(seconds, 1e-9)
            metrics["fps"] = 1.0 / max(seconds, 1e-9)
            per_image.append(metrics)
            if renders is not None:
                np.savez_compressed(renders / f"{Path(dataset.image_filenames[index]).stem}.npz", **arrays)
            if output_path is not None and save_images:
                for key, image in protocol_images(arrays, outputs.get("accumulation")).items():
                    save_png(Path(output_path) / f"{IMAGE_PREFIX}_{key}_{count:04d}.png", image)
            progress.advance(task)
    pipeline.train(was_training)
    result = protocol_metrics.aggregate(per_image, get_std=get_std)
    CONSOLE.print(
        f"two-video protocol: {len(per_image)} images, GT {evaluator.meta['source']}, "
        f"depth threshold {evaluator.threshold:.3g}, coverage {result.get('coverage', float('nan')):.3f}"
    )
    return result


def undefined_note(results: dict) -> Optional[str]:
    """One line naming the metrics of ``results`` that are undefined (NaN: no evaluation pixel was covered), or None."""
    undefined = sorted(
        k for k, v in results.items() if isinstance(v, float) and math.isnan(v) and not k.endswith("_std")
    )
    if not undefined:
        return None
    return (
        f"null: {', '.join(undefined)} undefined because no evaluation pixel was covered (on every image, no "
        "visible pixel had a model depth below the threshold)"
    )


def ns_eval_results(results: dict) -> dict:
    """``results`` as ``ns-eval`` should write them: NaN (not valid JSON) becomes None (``null``), and one console line
    says which metrics are undefined and why (``ns-eval`` itself calls ``json.dumps`` with NaN allowed)."""
    note = undefined_note(results)
    if note is not None:
        CONSOLE.print(f"two-video protocol: {note}")
    return protocol_metrics.json_safe(results)


def write_eval_json(
    path: Path, experiment_name: str, method_name: str, checkpoint: Optional[Path], results: dict, extra: dict
) -> None:
    """Write ``ns-eval``'s JSON layout (plus a ``protocol`` section), atomically.

    Undefined metrics (NaN: no pixel of any image was covered) are written as ``null`` and ``protocol.note`` says why.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = dict(extra)
    note = undefined_note(results)
    if note is not None:
        extra["note"] = note
    payload = protocol_metrics.json_safe(
        {
            "experiment_name": experiment_name,
            "method_name": method_name,
            "checkpoint": str(checkpoint) if checkpoint is not None else None,
            "results": results,
            "protocol": extra,
        }
    )
    atomic_write_json(path, payload, allow_nan=False)


@dataclass
class EvalProtocolArgs:
    """Arguments of ``prob3d-eval-protocol``."""

    load_config: Path
    """The ``config.yml`` of a run trained with ``nerfbusters-data``."""
    output_path: Path = Path("protocol.json")
    """Where to write the metrics JSON."""
    render_output_path: Optional[Path] = None
    """Also save per-image arrays (render, GT, visibility, mask, depths) in this folder, for
    ``prob3d-eval-table --panels`` (``ns-eval``'s option of that name)."""
    lpips: bool = True
    """Compute LPIPS (needs the AlexNet weights on disk; skipped with a warning otherwise)."""
    downscale_factor: int = 1
    """Evaluate at 1/f resolution (the released renders use ``--downscale-factor 2``)."""
    ground_truth: Literal["config", "exact", "pseudo"] = "config"
    """Ground truth to score against: the run's own ``nerfbusters-data --ground-truth`` choice (``config``), the
    frames' exact depth/normals (``exact``), or the ``prob3d-pseudo-gt`` folder of the dataset (``pseudo``)."""
    floaters: bool = False
    """Also measure floaters in 3D against the scene's exact mesh (``prob3d-make-scene`` scenes only; see
    :mod:`prob3d_plugins.protocol.floaters`): floater weight and volume, surface kept."""
    floater_band: float = 0.1
    """Distance from the true surface (dataset units) beyond which density counts as a floater."""


def _ground_truth_callback(choice: str) -> Callable[[Any], Any]:
    """An ``eval_setup`` callback that sets the run's two-video parser to ``choice`` ground truth."""

    def update(config: Any) -> Any:
        if choice == "config":
            return config
        parser = config.pipeline.datamanager.dataparser
        if not hasattr(parser, "ground_truth"):
            raise ConfigError(
                f"--ground-truth {choice}: the run's dataparser ({type(parser).__name__}) has no ground-truth choice; "
                "train on nerfbusters-data"
            )
        parser.ground_truth = choice
        return config

    return update


def evaluate_run(args: EvalProtocolArgs) -> dict:
    """``prob3d-eval-protocol``'s work: load the run as ``ns-eval`` does, evaluate it (:func:`evaluate_pipeline`),
    write the JSON (:func:`write_eval_json`), and return the results."""
    config, pipeline, checkpoint = load_run(
        args.load_config, "test", update_config_callback=_ground_truth_callback(args.ground_truth)
    )
    results = evaluate_pipeline(
        pipeline,
        output_path=args.render_output_path,
        get_std=True,
        use_lpips=args.lpips,
        downscale_factor=args.downscale_factor,
    )
    if args.floaters:
        from prob3d_plugins.protocol.floaters import floater_metrics_of_pipeline

        results.update(floater_metrics_of_pipeline(pipeline, band=args.floater_band))
    meta = pipeline.datamanager.eval_dataset.metadata["two_video_protocol"]
    extra = {
        "ground_truth": meta["source"],
        "depth_threshold": meta["depth_threshold"],
        "min_views": meta["min_views"],
        "occlusion_aware": bool(meta.get("occlusion_aware")),
        "num_images": len(pipeline.datamanager.eval_dataset),
        "downscale_factor": args.downscale_factor,
        "metric_definitions": "ssim/lpips: released (images zeroed outside the mask, maps averaged over the mask); "
        "*_in_context: maps of the unmasked images averaged over the mask",
        "renders_dir": None if args.render_output_path is None else str(args.render_output_path / RENDERS_DIR_NAME),
    }
    write_eval_json(args.output_path, config.experiment_name, config.method_name, checkpoint, results, extra)
    return results
