"""``prob3d-collection``: an SRN-style collection (``prob3d-make-scene collection``) as one multi-scene dataset.

The folder holds ``collection.json`` (``{"instances": [{"path", "instance", "mesh", "split": "train"|"heldout"}],
"layout": "blender", ...}``) and one Blender-layout folder per instance (``transforms_{train,val,test}.json``,
RGBA PNGs, exact z-depth ``.npy``). The parser reads only instances with ``split == "train"``: held-out instances are
never part of any split it returns, so a multi-scene model never trains (or evaluates) on them. Its ``train`` split is
the training views of every training instance, its ``val``/``test`` split their evaluation views (novel views of the
training scenes).

Every camera carries ``Cameras.metadata["scene_index"]`` (``[N, 1]`` long), which nerfstudio copies onto each ray
(``ray_bundle.metadata["scene_index"]``), so the model knows the scene of every ray of a mixed batch.
``DataparserOutputs.metadata`` carries ``scene_names`` (instance folder names, index = scene index),
``num_scenes`` and ``scene_shard`` (``(rank, world_size)``; see :class:`CollectionDataParserConfig.shard_rank`).

Poses are used as written (no re-centring or scaling): the objects sit in ``[-0.5, 0.5]^3`` (yaw-rotated, so up to
~0.71 in x/y), cameras on a sphere of radius 2.6. :func:`load_instance_views` reads one instance's views (images
composited on white, depth, cameras) for posterior sampling on held-out instances.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Type

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from PIL import Image

from prob3d_plugins.common.constants import SCENE_BOUND
from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.common.files import read_json

COLLECTION_FILE = "collection.json"
"""Name of the collection's index file."""


class CollectionError(Prob3dError, ValueError):
    """Bad collection folder or a scene name / split that the collection does not have."""


def read_collection(root: Path) -> dict:
    """``collection.json`` of ``root``, checked; :class:`CollectionError` otherwise."""
    path = Path(root) / COLLECTION_FILE
    if not path.is_file():
        raise CollectionError(
            f"{root} is not a collection folder (no {COLLECTION_FILE}); make one with `prob3d-make-scene collection`"
        )
    data = read_json(path, CollectionError)
    if not isinstance(data, dict) or not isinstance(data.get("instances"), list) or not data["instances"]:
        raise CollectionError(f"{path} lists no instances")
    if data.get("layout", "blender") != "blender":
        raise CollectionError(f"{path}: layout {data.get('layout')!r} is not supported (only 'blender')")
    return data


def instance_names(root: Path, split: Literal["train", "heldout", "all"] = "train") -> list[str]:
    """Instance folder names of a split, in collection order."""
    instances = read_collection(root)["instances"]
    return [str(i["path"]) for i in instances if split == "all" or i.get("split", "train") == split]


def resolve_scene(root: Path, scene: str, split: Literal["train", "heldout", "all"] = "heldout") -> str:
    """The instance folder name for ``scene`` (a folder name like ``instance_00007`` or an instance number)."""
    entries = read_collection(root)["instances"]
    for entry in entries:
        if scene in (str(entry["path"]), str(entry.get("instance"))):
            if split != "all" and entry.get("split", "train") != split:
                raise CollectionError(f"scene {scene!r} is a {entry.get('split', 'train')!r} instance, not {split!r}")
            return str(entry["path"])
    names = [str(e["path"]) for e in entries if split == "all" or e.get("split", "train") == split]
    raise CollectionError(f"scene {scene!r} is not in the collection {root}; {split} scenes: {', '.join(names)}")


@dataclass
class InstanceViews:
    """The views of one split of one instance, ready for rendering losses."""

    cameras: Cameras
    """``N`` cameras (scene units, OpenGL axes)."""
    images: torch.Tensor
    """``[N, H, W, 3]`` float RGB in [0, 1], composited on white."""
    alpha: torch.Tensor
    """``[N, H, W]`` float opacity of the RGBA images."""
    depths: torch.Tensor
    """``[N, H, W]`` z-depth (along the optical axis), 0 where no surface."""
    names: list[str]
    """Frame names."""


def _transforms(folder: Path, split: str) -> dict:
    path = folder / f"transforms_{split}.json"
    if not path.is_file():
        raise CollectionError(f"{folder} has no transforms_{split}.json")
    return read_json(path, CollectionError)


def _image_path(folder: Path, file_path: str) -> Path:
    path = folder / file_path
    return path if path.suffix else path.with_suffix(".png")


def cameras_from_transforms(doc: dict, width: int, height: int) -> Cameras:
    """Pinhole cameras of a Blender ``transforms_*.json`` document (``camera_angle_x``; square pixels)."""
    focal = 0.5 * width / float(np.tan(0.5 * float(doc["camera_angle_x"])))
    if not doc["frames"]:
        raise CollectionError("a transforms file lists no frames")
    poses = torch.tensor(np.array([f["transform_matrix"] for f in doc["frames"]], dtype=np.float32))[:, :3, :4]
    return Cameras(
        camera_to_worlds=poses,
        fx=focal,
        fy=focal,
        cx=width / 2.0,
        cy=height / 2.0,
        width=width,
        height=height,
        camera_type=CameraType.PERSPECTIVE,
    )


def load_instance_views(root: Path, instance: str, split: Literal["train", "test"] = "train") -> InstanceViews:
    """Images (on white), alpha, depth and cameras of one instance's ``train`` (captured) or ``test`` views."""
    folder = Path(root) / instance
    doc = _transforms(folder, split)
    images, alphas, depths, names = [], [], [], []
    for frame in doc["frames"]:
        rgba = np.asarray(Image.open(_image_path(folder, frame["file_path"])).convert("RGBA"), dtype=np.float32) / 255
        alpha = rgba[..., 3]
        images.append(rgba[..., :3] * alpha[..., None] + (1.0 - alpha[..., None]))
        alphas.append(alpha)
        depth_path = folder / frame["depth_file_path"] if "depth_file_path" in frame else None
        depths.append(np.load(depth_path).astype(np.float32) if depth_path else np.zeros_like(alpha))
        names.append(Path(frame["file_path"]).name)
    height, width = images[0].shape[:2]
    return InstanceViews(
        cameras=cameras_from_transforms(doc, width, height),
        images=torch.from_numpy(np.stack(images)),
        alpha=torch.from_numpy(np.stack(alphas)),
        depths=torch.from_numpy(np.stack(depths)),
        names=names,
    )


@dataclass
class CollectionDataParserConfig(DataParserConfig):
    """Config of the ``prob3d-collection`` parser."""

    _target: Type = field(default_factory=lambda: Collection)
    """Target class to instantiate."""
    data: Path = Path("data/collection")
    """Collection folder (holds ``collection.json``)."""
    max_scenes: Optional[int] = None
    """Use only the first this many training instances (None: all)."""
    shard_rank: int = 0
    """This process's rank; set by :class:`~prob3d_plugins.triplane.datamanager.CollectionDataManager`
    from nerfstudio's ``local_rank``. With ``shard_world_size > 1`` the parser returns only the cameras of the scenes
    owned by this rank (scene ``s`` belongs to rank ``s % world_size``)."""
    shard_world_size: int = 1
    """Number of processes the scenes are sharded over (1: no sharding); set by the datamanager."""


class Collection(DataParser):
    """Multi-scene parser (see the module docstring)."""

    config: CollectionDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        root = Path(self.config.data)
        names = instance_names(root, "train")
        if not names:
            raise CollectionError(f"{root / COLLECTION_FILE} has no training instances")
        if self.config.max_scenes is not None:
            names = names[: self.config.max_scenes]
        rank, world = self.config.shard_rank, max(1, self.config.shard_world_size)
        json_split = "train" if split == "train" else "test"
        filenames: list[Path] = []
        poses, scene_index, depth_files = [], [], []
        first_doc: Optional[dict] = None
        width = height = 0
        for s, name in enumerate(names):
            if s % world != rank:
                continue
            folder = root / name
            doc = _transforms(folder, json_split)
            if first_doc is None:
                first_doc = doc
                width, height = Image.open(_image_path(folder, doc["frames"][0]["file_path"])).size
            elif abs(float(doc["camera_angle_x"]) - float(first_doc["camera_angle_x"])) > 1e-6:
                raise CollectionError(f"{folder}: every instance must share one camera_angle_x")
            for frame in doc["frames"]:
                filenames.append(_image_path(folder, frame["file_path"]))
                poses.append(np.asarray(frame["transform_matrix"], dtype=np.float32))
                scene_index.append(s)
                depth_files.append(folder / frame["depth_file_path"] if "depth_file_path" in frame else None)
        if first_doc is None:
            raise CollectionError(f"rank {rank} of {world} owns none of the {len(names)} training scenes")
        focal = 0.5 * width / float(np.tan(0.5 * float(first_doc["camera_angle_x"])))
        cameras = Cameras(
            camera_to_worlds=torch.from_numpy(np.stack(poses))[:, :3, :4],
            fx=focal,
            fy=focal,
            cx=width / 2.0,
            cy=height / 2.0,
            width=width,
            height=height,
            camera_type=CameraType.PERSPECTIVE,
            metadata={"scene_index": torch.tensor(scene_index, dtype=torch.long)[:, None]},
        )
        b = SCENE_BOUND
        return DataparserOutputs(
            image_filenames=filenames,
            cameras=cameras,
            alpha_color=torch.ones(3),
            scene_box=SceneBox(aabb=torch.tensor([[-b, -b, -b], [b, b, b]], dtype=torch.float32)),
            dataparser_scale=1.0,
            metadata={
                "scene_names": names,
                "num_scenes": len(names),
                "scene_shard": (rank, world),
                "depth_filenames": depth_files,
                "depth_convention": "z",
            },
        )
