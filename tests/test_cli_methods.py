"""Every method prob3d registers parses and trains 2 steps through ``ns-train``'s own command line.

``ns-train`` is ``tyro.cli(AnnotatedBaseConfigUnion)`` followed by ``nerfstudio.scripts.train.main``; the tests call
exactly those two (a subprocess per method would cost ~10 s of imports each), with the default dataparser of each
method and with ``prob3d-scene`` (or, where that parser cannot serve the method, the named parser the README uses).
Tiny 16 px scenes in each layout are made by ``prob3d-make-scene`` (Phototourism's COLMAP layout is converted from
the static scene).
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _our_methods() -> list[str]:
    eps = entry_points(group="nerfstudio.method_configs")
    return sorted(ep.name for ep in eps if ep.value.startswith("prob3d_plugins.method_configs."))


METHODS = _our_methods()

# method -> (the layout its default parser reads, other parsers to name on the command line)
LAYOUTS = {
    "kplanes": ("dynamic", ["prob3d-scene", "blender-data"]),
    "kplanes-small": ("static", ["prob3d-scene"]),
    "kplanes-dynamic": ("dynamic", ["dnerf-data"]),
    "kplanes-dynamic-small": ("dynamic", ["dnerf-data"]),
    "kplanes-appearance": ("phototourism", ["prob3d-scene"]),
    "kplanes-appearance-small": ("static", ["prob3d-scene"]),
    "nerfbusters": ("static", ["prob3d-scene"]),
    "nerfbusters-small": ("static", ["prob3d-scene"]),
    "nerfbusters-kplanes": ("static", ["prob3d-scene"]),
    "nerfbusters-kplanes-small": ("static", ["prob3d-scene"]),
    "disentangled-nerf": ("static", []),
    "disentangled-nerf-small": ("static", []),
    "triplane-latent": ("collection", []),
    "triplane-latent-small": ("collection", []),
}
# Options that only make the 2-step run cheaper on a CPU (each still trains the method's own model and losses).
FASTER = {
    "nerfbusters": ["--pipeline.model.num-cubes", "1", "--pipeline.model.cube-chunk", "1"],
    "nerfbusters-small": ["--pipeline.model.num-cubes", "1", "--pipeline.model.cube-chunk", "1"],
    "nerfbusters-kplanes": ["--pipeline.model.num-cubes", "1", "--pipeline.model.cube-chunk", "1"]
    + ["--pipeline.model.grid-base-resolution", "16", "16", "16"],
    "nerfbusters-kplanes-small": ["--pipeline.model.num-cubes", "1", "--pipeline.model.cube-chunk", "1"],
    "kplanes": ["--pipeline.model.grid-base-resolution", "16", "16", "16"],
    "kplanes-dynamic": ["--pipeline.model.grid-base-resolution", "16", "16", "16"],
    "kplanes-appearance": ["--pipeline.model.grid-base-resolution", "16", "16", "16"],
    "disentangled-nerf": ["--pipeline.model.hash-num-levels", "4", "--pipeline.model.hash-max-res", "64"],
}
PARSER_LAYOUT = {
    "prob3d-scene": "static",
    "blender-data": "dynamic",
    "dnerf-data": "dynamic",
}


def cli(args: list[str]):
    """``ns-train ARGS`` up to the parsed config (or the SystemExit of tyro), output captured."""
    import tyro
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            return tyro.cli(AnnotatedBaseConfigUnion, args=args), buf.getvalue()
        except SystemExit as exc:
            return exc, buf.getvalue()


def test_every_registered_method_is_covered():
    assert len(METHODS) >= 12, METHODS
    assert set(METHODS) == set(LAYOUTS), "add the new method to LAYOUTS"


@pytest.mark.parametrize("method", METHODS)
def test_help_parses_with_default_and_named_parsers(method):
    result, out = cli([method, "--help"])
    assert isinstance(result, SystemExit) and result.code == 0, out[-3000:]
    assert "--max-num-iterations" in out
    for parser in LAYOUTS[method][1]:
        result, out = cli([method, parser, "--help"])
        assert isinstance(result, SystemExit) and result.code == 0, out[-3000:]


def _phototourism(static: Path, out: Path) -> Path:
    """The static scene in Phototourism's COLMAP layout (``dense/sparse/{cameras,images}.bin``, ``dense/images``)."""
    from nerfstudio.data.utils import colmap_parsing_utils as cu

    meta = json.loads((static / "transforms.json").read_text())
    (out / "dense" / "sparse").mkdir(parents=True)
    (out / "dense" / "images").mkdir(parents=True)
    cams, imgs = {}, {}
    for i, frame in enumerate(meta["frames"], start=1):
        c2w = np.array(frame["transform_matrix"], dtype=np.float64)
        c2w[:3, 1:3] *= -1  # OpenGL -> OpenCV axes
        w2c = np.linalg.inv(c2w)
        name = Path(frame["file_path"]).name
        shutil.copy(static / frame["file_path"], out / "dense" / "images" / name)
        params = np.array([frame["fl_x"], frame["fl_y"], frame["cx"], frame["cy"]])
        cams[i] = cu.Camera(id=i, model="PINHOLE", width=frame["w"], height=frame["h"], params=params)
        imgs[i] = cu.Image(
            id=i,
            qvec=cu.rotmat2qvec(w2c[:3, :3]),
            tvec=w2c[:3, 3],
            camera_id=i,
            name=name,
            xys=np.zeros((0, 2)),
            point3D_ids=np.zeros(0, dtype=np.int64),
        )
    cu.write_cameras_binary(cams, out / "dense" / "sparse" / "cameras.bin")
    cu.write_images_binary(imgs, out / "dense" / "sparse" / "images.bin")
    return out


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    """16 px scenes in every layout the methods read."""
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("cli_scenes")
    small = ["--resolution", "16", "--num-train", "4", "--num-eval", "2", "--no-progress"]
    out = {}
    for kind in ("static", "dynamic"):
        out[kind] = root / kind
        assert make_scene([kind, "--output-dir", str(out[kind]), *small]) == 0
    out["collection"] = root / "collection"
    args = ["collection", "--output-dir", str(out["collection"]), "--num-instances", "2", "--num-heldout", "1"]
    assert make_scene([*args, "--num-train", "3", "--num-eval", "1", "--resolution", "16", "--no-progress"]) == 0
    out["phototourism"] = _phototourism(out["static"], root / "phototourism")
    return out


def _run_two_steps(method: str, parser: str | None, data: Path, out: Path) -> Path:
    """``ns-train METHOD --max-num-iterations 2 ... [PARSER] --data DATA``; returns the run's config.yml."""
    from nerfstudio.scripts.train import main

    args = [
        method,
        "--max-num-iterations",
        "2",
        "--steps-per-save",
        "2",
        "--vis",
        "tensorboard",
        "--output-dir",
        str(out),
        "--machine.device-type",
        "cpu",
        "--pipeline.datamanager.train-num-rays-per-batch",
        "64",
        "--pipeline.datamanager.eval-num-rays-per-batch",
        "64",
        *FASTER.get(method, []),
    ]
    args += [parser, "--data", str(data)] if parser else ["--data", str(data)]
    config, text = cli(args)
    assert not isinstance(config, SystemExit), text[-3000:]
    main(config)
    configs = list(out.rglob("config.yml"))
    assert len(configs) == 1, configs
    ckpts = list(configs[0].parent.glob("nerfstudio_models/step-*.ckpt"))
    assert ckpts, f"{method}: no checkpoint written"
    return configs[0]


CASES = [(m, None) for m in METHODS] + [(m, p) for m in METHODS for p in LAYOUTS[m][1]]


@pytest.mark.parametrize(("method", "parser"), CASES, ids=[f"{m}-{p or 'default'}" for m, p in CASES])
def test_two_steps_through_ns_train(method, parser, scenes, tmp_path):
    layout = PARSER_LAYOUT[parser] if parser else LAYOUTS[method][0]
    config = _run_two_steps(method, parser, scenes[layout], tmp_path / "outputs")
    text = config.read_text()
    assert f"method_name: {method}" in text
