"""The installed console commands, run as subprocesses the way a user runs them (the in-process tests call their
``main`` instead): ``prob3d-make-scene`` makes 16 px scenes, ``ns-train`` trains each method 2 steps, ``ns-eval``
writes the metrics JSON and ``ns-render`` the images (with the output names the README advertises).

The commands are the ones installed next to this Python (the venv's ``bin``); one CPU thread each, no viewer.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BIN = Path(sys.executable).parent
"""Where pip installed the console scripts of this environment."""
RES = 16
"""Image side of every toy scene here."""
NUM_EVAL = 2
"""Evaluation views of the static scene (the ``test`` split that ns-render renders)."""
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
"""One CPU thread per command and no GPU: the default device resolves to the CPU."""
TWO_STEPS = [
    "--max-num-iterations",
    "2",
    "--steps-per-save",
    "2",
    "--vis",
    "tensorboard",
    "--viewer.quit-on-train-completion",
    "True",
    "--pipeline.datamanager.train-num-rays-per-batch",
    "64",
    "--pipeline.datamanager.eval-num-rays-per-batch",
    "64",
]
"""ns-train options of every run: 2 steps, a checkpoint at the end, no viewer, small batches."""


def command(name: str, *args: str, cwd: Path, timeout: float = 150) -> subprocess.CompletedProcess:
    """Run the installed console script ``name`` with ``args`` in ``cwd``; fail with its output's tail unless it
    exits 0."""
    exe = BIN / name
    assert exe.is_file(), f"{name} is not installed in {BIN}"
    proc = subprocess.run(
        [str(exe), *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert proc.returncode == 0, (
        f"{name} {' '.join(args)} exited {proc.returncode}:\n{(proc.stdout + proc.stderr)[-4000:]}"
    )
    return proc


def train(method: str, data: Path, out: Path, *args: str, parser: tuple[str, ...] = ()) -> Path:
    """``ns-train METHOD`` 2 steps on ``data`` under ``out``; the run's config.yml (after checking its checkpoint)."""
    command(
        "ns-train", method, *TWO_STEPS, "--output-dir", str(out), *args, *parser, "--data", str(data), cwd=out.parent
    )
    configs = list(out.rglob("config.yml"))
    assert len(configs) == 1, configs
    assert f"method_name: {method}" in configs[0].read_text()
    assert list((configs[0].parent / "nerfstudio_models").glob("step-*.ckpt")), f"{method}: no checkpoint"
    return configs[0]


def images(folder: Path) -> list[np.ndarray]:
    """The images ns-render wrote in ``folder``, as arrays."""
    from PIL import Image

    files = sorted(folder.glob("*.jpg")) + sorted(folder.glob("*.png"))
    return [np.asarray(Image.open(f).convert("RGB")) for f in files]


def assert_rendered(folder: Path, count: int, varied: bool = True) -> None:
    """``count`` RES x RES images in ``folder``; with ``varied``, none is a single colour."""
    found = images(folder)
    assert len(found) == count, f"{folder}: {len(found)} images, expected {count}"
    for image in found:
        assert image.shape == (RES, RES, 3), (folder, image.shape)
        if varied:
            assert image.astype(float).std() > 0.5, f"{folder}: an image of one colour"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    """A static, a dynamic and a collection scene, made by the installed ``prob3d-make-scene``."""
    root = tmp_path_factory.mktemp("installed")
    small = ["--resolution", str(RES), "--num-train", "4", "--num-eval", str(NUM_EVAL), "--no-progress"]
    out = {"root": root}
    for kind in ("static", "dynamic"):
        out[kind] = root / kind
        command("prob3d-make-scene", kind, "--output-dir", str(out[kind]), *small, cwd=root)
    assert len(json.loads((out["static"] / "transforms.json").read_text())["frames"]) == 4 + NUM_EVAL
    out["collection"] = root / "collection"
    collection = ["--num-instances", "2", "--num-heldout", "1", "--num-train", "3", "--num-eval", "2"]
    command(
        "prob3d-make-scene", "collection", "--output-dir", str(out["collection"]), *collection,
        "--resolution", str(RES), "--no-progress", cwd=root,
    )  # fmt: skip
    assert (out["collection"] / "instance_00000" / "transforms_train.json").is_file()
    return out


@pytest.fixture(scope="module")
def kplanes_run(scenes) -> Path:
    """config.yml of ``kplanes-small`` trained 2 steps on the static scene with its default parser."""
    out = scenes["root"] / "kplanes_small"
    out.mkdir()
    return train("kplanes-small", scenes["static"], out / "outputs")


def test_kplanes_train_eval_render(kplanes_run, tmp_path):
    """ns-train -> ns-eval (the metrics JSON) -> ns-render dataset (rgb and depth of every test view)."""
    command("ns-eval", "--load-config", str(kplanes_run), "--output-path", str(tmp_path / "eval.json"), cwd=tmp_path)
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["method_name"] == "kplanes-small"
    for key in ("psnr", "ssim"):
        assert math.isfinite(result["results"][key]), result
    assert 0 < result["results"]["psnr"] < 60
    render = tmp_path / "render"
    args = ["--load-config", str(kplanes_run), "--split", "test", "--output-path", str(render)]
    command("ns-render", "dataset", *args, cwd=tmp_path)
    for name in ("rgb", "depth", "gt-rgb"):
        assert_rendered(render / "test" / name, NUM_EVAL)


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ns-render camera-path needs ffmpeg, even for images")
def test_kplanes_render_camera_path(kplanes_run, scenes, tmp_path):
    """A two-camera path (the evaluation poses, in the run's normalised world as the viewer writes it) renders as
    images."""
    transform = json.loads((kplanes_run.parent / "dataparser_transforms.json").read_text())
    t, scale = np.asarray(transform["transform"]), transform["scale"]
    meta = json.loads((scenes["static"] / "transforms.json").read_text())
    path = []
    for frame in [f for f in meta["frames"] if "eval" in f["file_path"]]:
        c2w = t @ np.asarray(frame["transform_matrix"])
        c2w[:3, 3] *= scale
        fov = math.degrees(2 * math.atan(RES / 2 / meta["fl_y"]))
        path.append({"camera_to_world": np.vstack([c2w, [0, 0, 0, 1]]).ravel().tolist(), "fov": fov, "aspect": 1})
    camera_path = {"camera_type": "perspective", "render_height": RES, "render_width": RES, "seconds": 1.0}
    (tmp_path / "path.json").write_text(json.dumps({**camera_path, "camera_path": path}))
    args = ["--load-config", str(kplanes_run), "--camera-path-filename", str(tmp_path / "path.json")]
    command("ns-render", "camera-path", *args, "--output-format", "images", "--output-path", "frames", cwd=tmp_path)
    assert_rendered(tmp_path / "frames", len(path))


def test_kplanes_dynamic_renders_static_and_dynamic_parts(scenes, tmp_path):
    """The README's ``ns-render --rendered-output-names rgb_static rgb_dynamic_residual`` on a dynamic run."""
    config = train("kplanes-dynamic-small", scenes["dynamic"], tmp_path / "outputs")
    names = ["rgb_static", "rgb_dynamic_residual"]
    args = ["--load-config", str(config), "--split", "test", "--output-path", str(tmp_path / "render")]
    command("ns-render", "dataset", *args, "--rendered-output-names", *names, cwd=tmp_path)
    assert sorted(p.name for p in (tmp_path / "render" / "test").iterdir()) == sorted(names)
    assert_rendered(tmp_path / "render" / "test" / "rgb_static", NUM_EVAL)
    # the time planes start at 1, so the residual of a 2-step run may be all zero
    assert_rendered(tmp_path / "render" / "test" / "rgb_dynamic_residual", NUM_EVAL, varied=False)


def test_nerfbusters_fine_tunes_a_nerfacto_run(scenes, tmp_path):
    """nerfacto (normals on, the two-video parser: the fields nerfbusters-small loads) then nerfbusters-small
    initialised from it, both through ns-train."""
    nerfacto = train(
        "nerfacto", scenes["static"], tmp_path / "nerfacto",
        "--pipeline.model.predict-normals", "True", "--pipeline.model.camera-optimizer.mode", "off",
        parser=("nerfbusters-data",),
    )  # fmt: skip
    faster = ["--pipeline.model.num-cubes", "1", "--pipeline.model.cube-chunk", "1"]
    config = train(
        "nerfbusters-small", scenes["static"], tmp_path / "outputs",
        "--pipeline.init-checkpoint", str(nerfacto.parent), *faster,
    )  # fmt: skip
    assert nerfacto.parent.name in config.read_text()  # its init_checkpoint (a path saved as its parts)


def test_disentangled_nerf_renders_its_volumes(scenes, tmp_path):
    """disentangled-nerf-small 2 steps, then ns-render of the background and foreground volumes (README)."""
    config = train("disentangled-nerf-small", scenes["static"], tmp_path / "outputs")
    names = ["rgb_background", "rgb_foreground"]
    args = ["--load-config", str(config), "--split", "test", "--output-path", str(tmp_path / "render")]
    command("ns-render", "dataset", *args, "--rendered-output-names", *names, cwd=tmp_path)
    assert_rendered(tmp_path / "render" / "test" / "rgb_background", NUM_EVAL)
    # an untrained foreground volume is empty: its image may be one colour
    assert_rendered(tmp_path / "render" / "test" / "rgb_foreground", NUM_EVAL, varied=False)


def test_triplane_latent_trains_on_a_collection(scenes, tmp_path):
    """triplane-latent-small 2 steps on a 2-instance collection with its collection parser."""
    config = train("triplane-latent-small", scenes["collection"], tmp_path / "outputs")
    assert "CollectionDataParserConfig" in config.read_text()
