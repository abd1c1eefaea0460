"""Pictures where people look: ns-eval's PNGs on nerfbusters-data, colour bars on the maps, H.264 videos."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from prob3d_plugins.video import VideoError, write_h264


def _video_info(path: Path) -> dict:
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(video=0))
        return {
            "codec": stream.codec_context.name,
            "pix_fmt": stream.codec_context.pix_fmt,
            "size": (stream.width, stream.height),
            "frames": frames,
            "rate": stream.average_rate,
        }


# ---- videos ---------------------------------------------------------------------------------------------------------


def test_write_h264_is_browser_playable_even_for_odd_sizes(tmp_path):
    frames = [np.full((15, 21, 3), 12 * i, np.uint8) for i in range(6)]
    path = write_h264(tmp_path / "sub" / "v.mp4", frames, fps=7.5)
    info = _video_info(path)
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert info["size"] == (22, 16) and info["frames"] == 6 and float(info["rate"]) == 7.5
    assert sorted(p.name for p in path.parent.iterdir()) == ["v.mp4"]  # no temporary file left


def test_write_h264_rejects_bad_input_in_one_line(tmp_path):
    with pytest.raises(VideoError, match="no frames to write"):
        write_h264(tmp_path / "v.mp4", [], fps=10)
    with pytest.raises(VideoError, match="uint8 \\[H, W, 3\\]"):
        write_h264(tmp_path / "v.mp4", [np.zeros((8, 8, 3), np.float32)], fps=10)
    with pytest.raises(VideoError, match="frame 1 is"):
        write_h264(tmp_path / "v.mp4", [np.zeros((8, 8, 3), np.uint8), np.zeros((10, 8, 3), np.uint8)], fps=10)
    with pytest.raises(VideoError, match="positive"):
        write_h264(tmp_path / "v.mp4", [np.zeros((8, 8, 3), np.uint8)], fps=0)
    assert not (tmp_path / "v.mp4").exists() and not list(tmp_path.iterdir())


def test_two_video_scene_encoder_writes_h264(tmp_path):
    from prob3d_plugins.scenes.two_videos import encode_video

    frames = [np.random.default_rng(i).integers(0, 255, (16, 24, 3), dtype=np.uint8) for i in range(4)]
    codec = encode_video(tmp_path / "train.mp4", frames, fps=30.0)
    info = _video_info(tmp_path / "train.mp4")
    assert codec in ("libx264", "h264", "libopenh264")
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p" and info["frames"] == 4


# ---- colour bars ----------------------------------------------------------------------------------------------------


def _colorbar_labels(fig) -> list[str]:
    """Labels of the figure's colour-bar axes (axes that carry a colour bar's long axis)."""
    return [ax.get_ylabel() for ax in fig.axes if getattr(ax, "_colorbar", None) is not None]


def test_map_figure_has_a_labelled_colour_bar_and_extra_width(tmp_path):
    from prob3d_plugins.figures import map_figure, save_map

    image = np.linspace(0.0, 2.0, 16 * 16).reshape(16, 16)
    fig = map_figure(image, "depth std (scene units)")
    assert _colorbar_labels(fig) == ["depth std (scene units)"]
    bar = fig.axes[0].images[0]
    assert bar.get_clim() == (0.0, 2.0)
    path = save_map(tmp_path / "m.png", image, "depth std (scene units)", vmax=1.0)
    width, height = Image.open(path).size
    assert width > height * 1.2  # a square map plus its colour bar


def test_eval_table_panel_has_two_labelled_colour_bars():
    from prob3d_plugins.scripts.eval_table import ERROR_LABEL, VISIBILITY_LABEL, panel_figure

    rng = np.random.default_rng(0)
    arrays = {
        "rgb": rng.integers(0, 255, (12, 18, 3), dtype=np.uint8),
        "gt_rgb": rng.integers(0, 255, (12, 18, 3), dtype=np.uint8),
        "visibility": rng.integers(0, 7, (12, 18)).astype(np.uint16),
        "mask": rng.random((12, 18)) > 0.5,
    }
    fig = panel_figure(arrays)
    assert _colorbar_labels(fig) == [VISIBILITY_LABEL, ERROR_LABEL]
    vis_image, err_image = fig.axes[2].images[0], fig.axes[3].images[0]
    assert vis_image.get_clim() == (0.0, 6.0) or vis_image.get_clim()[1] == float(arrays["visibility"].max())
    err = np.ma.getmaskarray(err_image.get_array())
    assert (err == ~arrays["mask"]).all()  # outside the evaluation mask is masked (drawn grey)


# ---- ns-eval --render-output-path on nerfbusters-data ---------------------------------------------------------------


def test_protocol_images_are_nerfstudio_style_pictures():
    from prob3d_plugins.evaluation.protocol import protocol_images

    h, w = 6, 8
    gt_depth = np.full((h, w), 2.0, np.float32)
    gt_depth[0] = 0.0  # no surface
    depth = np.full((h, w), 3.0, np.float32)
    depth[1] = np.inf  # empty ray
    arrays = {
        "rgb": np.full((h, w, 3), 255, np.uint8),
        "gt_rgb": np.zeros((h, w, 3), np.uint8),
        "visibility": np.arange(h * w, dtype=np.uint16).reshape(h, w) % 4,
        "mask": np.ones((h, w), bool),
        "depth": depth,
        "gt_depth": gt_depth,
    }
    images = protocol_images(arrays, accumulation=torch.full((h, w, 1), 0.5))
    assert sorted(images) == ["accumulation", "depth", "img", "mask", "visibility"]
    assert (
        images["img"].shape == (h, 2 * w, 3) and (images["img"][:, :w] == 0).all() and (images["img"][:, w:] == 1).all()
    )
    assert images["depth"].shape == (h, 2 * w, 3)
    assert (images["depth"][0, :w] == 0).all() and (images["depth"][1, w:] == 0).all()  # no surface / empty: black
    assert (images["depth"][2:, :w] > 0).any(axis=-1).all()
    assert (images["visibility"][arrays["visibility"] == 0] == 0).all()
    for image in images.values():
        assert image.dtype in (np.float32, np.float64) and image.min() >= 0.0 and image.max() <= 1.0


def _train_tiny(data: Path, out: Path) -> Path:
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.dataparsers.nerfbusters_data import NerfbustersDataParserConfig

    config = copy.deepcopy(all_methods["kplanes-small"])
    dm = config.pipeline.datamanager
    dm.dataparser, dm.data = NerfbustersDataParserConfig(), data
    dm.train_num_rays_per_batch = dm.eval_num_rays_per_batch = 256
    config.max_num_iterations = config.steps_per_save = 2
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10_000
    config.machine.device_type = "cpu"
    config.vis = "tensorboard"
    config.output_dir = out
    config.experiment_name = "pictures"
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    return config.get_base_dir() / "config.yml"


def test_ns_eval_render_output_path_writes_pngs_as_nerfstudio_does(tmp_path, one_torch_thread):
    from prob3d_plugins.scripts.make_scene import main as make_scene

    scene = tmp_path / "scene"
    argv = ["static", "--out", str(scene), "--resolution", "24", "--num-train", "4", "--num-eval", "2", "--no-progress"]
    assert make_scene(argv) == 0
    config = _train_tiny(scene, tmp_path / "runs")
    renders, metrics = tmp_path / "renders", tmp_path / "eval.json"
    ns_eval = Path(sys.executable).with_name("ns-eval")
    cmd = [str(ns_eval), "--load-config", str(config), "--output-path", str(metrics)]
    proc = subprocess.run([*cmd, "--render-output-path", str(renders)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(metrics.read_text())["results"]
    assert "coverage" in results and "psnr" in results  # the protocol's metrics
    names = sorted(p.name for p in renders.glob("*.png"))
    keys = ("accumulation", "depth", "img", "mask", "visibility")
    assert names == sorted(f"eval_{k}_{i:04d}.png" for k in keys for i in range(2))
    assert Image.open(renders / "eval_img_0000.png").size == (2 * 24, 24)  # GT | render, nerfstudio's layout
    assert Image.open(renders / "eval_depth_0001.png").mode == "RGB"
    arrays = sorted((renders / "protocol_renders").glob("*.npz"))  # the arrays, for prob3d-eval-table --panels
    assert [p.stem for p in arrays] == ["frame_eval_00000", "frame_eval_00001"]
    with np.load(arrays[0]) as a:
        assert a["depth"].shape == (24, 24) and a["rgb"].shape == (24, 24, 3)
