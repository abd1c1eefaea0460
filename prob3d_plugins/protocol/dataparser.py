"""``nerfbusters-data``: two captures of one scene, one to train on and one to evaluate on (thesis sec. 5.5).

It reads two layouts, both nerfstudio-data folders (``transforms.json`` + images):

- the public Nerfbusters layout: the COLMAP-output ``transforms.json`` of ``ns-process-data``, frames of the
  training video named ``frame_XXXXX`` (video 0) and those of the evaluation video ``frame_1_XXXXX`` (video 1;
  ``frame_<k>_XXXXX`` is video k);
- ``prob3d-make-scene static`` output: ``frame_train_XXXXX`` (video 0) and ``frame_eval_XXXXX`` (video 1), with
  exact z-depth and normals per frame.

Poses are oriented, centred and scaled by nerfstudio's own code over the frames of **all** videos before the
split (nerfstudio-data normalises all frames, then selects), so models trained on one video and on both share
one frame. Train split = the videos in ``train_videos`` (default: the training video only; ``0 1`` trains the
pseudo-ground-truth model); test split = the evaluation video.

Metadata (``DataparserOutputs.metadata``):

- ``video_indices``: the video of every image of the split; ``training_video_mask``: which of them came from the
  training video (``training_video``);
- ``two_video_protocol`` (test split), what the evaluation needs: the training-video cameras (for the visibility
  masks), the depth threshold, and the ground truth of each evaluation frame: exact (toy scenes) or the
  pseudo-ground truth written by ``prob3d-pseudo-gt`` in ``<data>/pseudo_gt/``. Ground truth is stored as z-depth in
  the dataset's units and normals in the dataset's world frame; :mod:`prob3d_plugins.protocol.evaluate` converts
  them to the parser's frame with ``dataparser_scale`` and ``dataparser_transform``.
"""

from __future__ import annotations

import contextlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal, Optional, Sequence, Tuple, Type

import numpy as np
import torch
from nerfstudio.data.dataparsers import nerfstudio_dataparser
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs

from prob3d_plugins.common.errors import TwoVideoDataError  # defined there; importable from here as before
from prob3d_plugins.common.files import read_json
from prob3d_plugins.scenes.dataparser import Prob3dScene, Prob3dSceneDataParserConfig

PSEUDO_GT_DIR = "pseudo_gt"
"""Folder (inside the dataset) that ``prob3d-pseudo-gt`` writes."""
PSEUDO_GT_MANIFEST = "pseudo_gt.json"
"""Manifest of that folder."""
PSEUDO_GT_FRAME = "transforms.json world, applied_transform removed"
"""``frame`` of a pseudo-GT manifest whose normals are in the dataset's frame (older manifests have no ``frame``: their
normals are in the frame of nerfstudio's ``dataparser_transform``, which includes ``applied_transform``; both are
read correctly)."""

_PUBLIC = re.compile(r"^frame_(?:(\d+)_)?(\d+)$")
_OURS = re.compile(r"^frame_(train|eval)_(\d+)$")


def video_index(path: Path | str) -> int:
    """Video of a frame from its name: ``frame_XXXXX`` -> 0, ``frame_K_XXXXX`` -> K, ``frame_train_*`` -> 0,
    ``frame_eval_*`` -> 1."""
    stem = Path(path).stem
    ours = _OURS.match(stem)
    if ours:
        return 0 if ours.group(1) == "train" else 1
    public = _PUBLIC.match(stem)
    if public:
        return int(public.group(1)) if public.group(1) is not None else 0
    raise TwoVideoDataError(
        f"{path}: frame name outside the two-video layout (expected frame_XXXXX / frame_1_XXXXX, or "
        "frame_train_XXXXX / frame_eval_XXXXX)"
    )


@dataclass
class NerfbustersDataParserConfig(Prob3dSceneDataParserConfig):
    """Config of the ``nerfbusters-data`` parser (the two-video protocol)."""

    _target: Type = field(default_factory=lambda: NerfbustersData)
    """Target class to instantiate."""
    orientation_method: Literal["auto", "pca", "up", "vertical", "none"] = "auto"
    """Orientation over the frames of both videos: ``auto`` = nerfstudio's default ``up`` for real captures, ``none``
    for our toy scenes (already z-up and centred on the object; see ``prob3d-scene``)."""
    center_method: Literal["auto", "poses", "focus", "none"] = "auto"
    """Centring over the frames of both videos: ``auto`` = ``poses`` for real captures, ``none`` for toy scenes."""
    auto_scale_poses: bool = True
    """Scale the poses of both videos into nerfstudio's unit box (this is what makes the depth threshold 2.0)."""
    train_videos: Tuple[int, ...] = (0,)
    """Videos of the train split: ``0`` for the protocol, ``0 1`` for the pseudo-ground-truth model."""
    eval_video: int = 1
    """Video of the test split."""
    training_video: int = 0
    """The capture whose cameras define visibility (``training_video_mask``, the visibility masks and loss)."""
    depth_threshold: Optional[float] = 2.0
    """Evaluation mask: the model's depth must be below this (normalised units). The paper's rule is 2 x the largest
    distance between camera origins, which it states as 2.0 in nerfstudio's box; None computes 2 x that distance."""
    min_views: int = 1
    """A pixel is visible when at least this many training-video cameras see its ground-truth point."""
    ground_truth: Literal["auto", "exact", "pseudo"] = "auto"
    """Evaluation ground truth: exact per-frame depth/normals (toy scenes), the pseudo-GT of ``prob3d-pseudo-gt``, or
    whichever exists (exact first)."""
    occlusion_aware_visibility: bool = False
    """Count a training camera only if the GT point is not behind the surface it saw (needs depth of the training
    frames). Off = the paper's frustum-only test."""


def _split_indices(videos: Sequence[int], selected: Sequence[int]) -> np.ndarray:
    return np.array([i for i, v in enumerate(videos) if v in selected], dtype=np.int64)


class NerfbustersData(Prob3dScene):
    """The two-video data parser (see the module docstring)."""

    config: NerfbustersDataParserConfig

    @contextlib.contextmanager
    def _select(self, train_selection: Sequence[int], eval_selection: Sequence[int]) -> Iterator[None]:
        """Make nerfstudio-data's filename split pick frames by video (the split happens after the joint
        normalisation inside nerfstudio's parser, which is why we hook it rather than filter its output)."""
        original = nerfstudio_dataparser.get_train_eval_split_filename

        def by_video(image_filenames: list) -> tuple[np.ndarray, np.ndarray]:
            videos = [video_index(p) for p in image_filenames]
            if self.config.eval_video not in videos:
                raise TwoVideoDataError(
                    f"{self._meta_path()}: no frames of the evaluation video {self.config.eval_video} "
                    f"(videos found: {sorted(set(videos))})"
                )
            return (
                _split_indices(videos, train_selection),
                _split_indices(videos, eval_selection),
            )

        nerfstudio_dataparser.get_train_eval_split_filename = by_video
        try:
            yield
        finally:
            nerfstudio_dataparser.get_train_eval_split_filename = original

    def _meta_path(self) -> Path:
        data = self.config.data
        return data if data.suffix == ".json" else data / "transforms.json"

    def _is_toy_scene(self) -> bool:
        return (self._meta_path().parent / "prob3d_scene.json").exists()

    def _parse(self, split: str, train_selection: Sequence[int]) -> DataparserOutputs:
        self.config.eval_mode = "filename"
        toy = self._is_toy_scene()
        if self.config.orientation_method == "auto":
            self.config.orientation_method = "none" if toy else "up"
        if self.config.center_method == "auto":
            self.config.center_method = "none" if toy else "poses"
        with self._select(train_selection, [self.config.eval_video]):
            outputs = super()._generate_dataparser_outputs(split)
        if len(outputs.image_filenames) == 0:
            raise TwoVideoDataError(f"{self._meta_path()}: no frames of videos {list(train_selection)} for '{split}'")
        return outputs

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        read_json(self._meta_path(), TwoVideoDataError)  # missing or truncated: one line naming the file
        outputs = self._parse(split, self.config.train_videos)
        videos = [video_index(p) for p in outputs.image_filenames]
        extra: dict = {
            "video_indices": videos,
            "training_video_mask": [v == self.config.training_video for v in videos],
            "bounded_scene": self._is_toy_scene(),
        }
        if split != "train":
            extra["two_video_protocol"] = self._protocol_metadata(outputs)
        outputs.metadata = {**outputs.metadata, **extra}
        return outputs

    # ----------------------------------------------------------------------------------------------------------
    def _protocol_metadata(self, test: DataparserOutputs) -> dict:
        """What the evaluation needs, for the test split (see :mod:`prob3d_plugins.protocol.evaluate`)."""
        training = self._parse("train", [self.config.training_video])
        everything = self._parse("train", sorted(set(video_index(p) for p in self._all_frame_names())))
        origins = everything.cameras.camera_to_worlds[:, :3, 3]
        spread = float(torch.cdist(origins, origins).max())
        threshold = self.config.depth_threshold if self.config.depth_threshold is not None else 2.0 * spread
        gt = self._ground_truth(test)
        train_depths = self._ground_truth(training, required=False) if self.config.occlusion_aware_visibility else None
        dataset_scale, dataset_rotation = self._dataset_to_parser(test)
        legacy = gt is not None and gt.pop("legacy_frame", False)
        if self.config.occlusion_aware_visibility and train_depths is None:
            raise TwoVideoDataError(
                f"{self._meta_path()}: occlusion-aware visibility needs depth for the training-video frames "
                "(exact GT, or `prob3d-pseudo-gt --include-training-frames`)"
            )
        return {
            "training_cameras": training.cameras,
            "training_depth_filenames": None if train_depths is None else train_depths["depth_filenames"],
            "occlusion_aware": self.config.occlusion_aware_visibility,
            "depth_threshold": float(threshold),
            "camera_spread": spread,
            "min_views": self.config.min_views,
            "dataset_scale": dataset_scale,
            "dataset_rotation": dataset_rotation,
            "gt_scale": float(test.dataparser_scale) if legacy else dataset_scale,
            "gt_rotation": test.dataparser_transform[:3, :3].float() if legacy else dataset_rotation,
            **(gt or {"source": None}),
        }

    def _dataset_to_parser(self, outputs: DataparserOutputs) -> tuple[float, torch.Tensor]:
        """Scale and rotation taking lengths and directions of the dataset's frame (the world of ``transforms.json``, in
        its units: where GT depth and normals are stored) to the parser's frame.

        nerfstudio folds the file's ``applied_transform`` (the COLMAP-world-to-file rotation that ``colmap_to_json``
        records; assumed for a folder with ``colmap/sparse/0``) into ``dataparser_transform`` and its
        ``applied_scale`` into ``dataparser_scale``, so that they map the *COLMAP* world; both are taken back out here.
        """
        meta = read_json(self._meta_path(), TwoVideoDataError)
        rotation = outputs.dataparser_transform[:3, :3].double()
        applied = meta.get("applied_transform")
        if applied is None and (self._meta_path().parent / "colmap" / "sparse" / "0").exists():
            applied = [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]]  # nerfstudio's fallback for COLMAP folders
        if applied is not None:
            rotation = rotation @ torch.linalg.inv(torch.tensor(applied, dtype=torch.float64)[:3, :3])
        scale = float(outputs.dataparser_scale) / float(meta.get("applied_scale", 1.0))
        return scale, rotation.float()

    def _all_frame_names(self) -> list[str]:
        meta = read_json(self._meta_path(), TwoVideoDataError)
        return [Path(f["file_path"]).name for f in meta["frames"]]

    def _ground_truth(self, outputs: DataparserOutputs, required: bool = True) -> Optional[dict]:
        """Per-image GT file lists (depth, normals, optional visibility) of ``outputs``' frames, or None."""
        root = self._meta_path().parent
        frames = {Path(f["file_path"]).stem: f for f in read_json(self._meta_path(), TwoVideoDataError)["frames"]}
        stems = [p.stem for p in outputs.image_filenames]
        exact = all("depth_file_path" in frames[s] and "normal_file_path" in frames[s] for s in stems)
        pseudo_root = root / PSEUDO_GT_DIR
        pseudo = (pseudo_root / PSEUDO_GT_MANIFEST).exists() and all(
            (pseudo_root / "depths" / f"{s}.npy").exists() for s in stems
        )
        choice = self.config.ground_truth
        if choice == "exact" or (choice == "auto" and exact):
            if not exact:
                raise TwoVideoDataError(f"{self._meta_path()}: frames lack exact depth/normals (depth_file_path)")
            gt = {
                "source": "exact",
                "depth_filenames": [root / frames[s]["depth_file_path"] for s in stems],
                "normal_filenames": [root / frames[s]["normal_file_path"] for s in stems],
                "visibility_filenames": None,
            }
        elif choice == "pseudo" or (choice == "auto" and pseudo):
            if not pseudo:
                if not required:
                    return None
                raise TwoVideoDataError(f"{pseudo_root}: no pseudo-ground truth for these frames; run prob3d-pseudo-gt")
            manifest = read_json(pseudo_root / PSEUDO_GT_MANIFEST, TwoVideoDataError)
            vis = [pseudo_root / "visibility" / f"{s}.npy" for s in stems]
            gt = {
                # written before the dataset frame dropped applied_transform: its normals are in the COLMAP world
                "legacy_frame": manifest.get("frame") != PSEUDO_GT_FRAME,
                "source": f"pseudo ({manifest.get('model', 'unknown model')})",
                "depth_filenames": [pseudo_root / "depths" / f"{s}.npy" for s in stems],
                "normal_filenames": [pseudo_root / "normals" / f"{s}.npy" for s in stems],
                "visibility_filenames": vis if all(v.exists() for v in vis) else None,
            }
        else:
            return None
        self._check_sizes(outputs, gt)
        return gt

    @staticmethod
    def _check_sizes(outputs: DataparserOutputs, gt: dict) -> None:
        """Every GT map must have the size of its (possibly downscaled) image."""
        heights = outputs.cameras.height.reshape(-1).tolist()
        widths = outputs.cameras.width.reshape(-1).tolist()
        for key in ("depth_filenames", "normal_filenames", "visibility_filenames"):
            for i, path in enumerate(gt.get(key) or []):
                if not Path(path).exists():
                    raise TwoVideoDataError(f"{path}: not found")
                shape = np.load(path, mmap_mode="r").shape
                if tuple(shape[:2]) != (int(heights[i]), int(widths[i])):
                    raise TwoVideoDataError(
                        f"{path}: map is {shape[1]}x{shape[0]} but its image is {int(widths[i])}x{int(heights[i])} "
                        "(was it made at another --downscale-factor?)"
                    )
