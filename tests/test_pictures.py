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

from prob3d_plugins.common.video import VideoError, write_h264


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
    data = path.read_bytes()
    assert 0 < data.find(b"moov") < data.find(b"mdat")  # the index first: a browser plays it while it loads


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


def test_identical_frames_encode_to_identical_videos(tmp_path):
    """The real-capture path reads the decoded pixels, so poses repeat only if the encoder does: 36 hand-held frames
    of the two-video scene (96 px) encoded three times decode to the same pixels (x264's macroblock-tree rate
    control, on by default, gave a different result on most encodes)."""
    import av

    from prob3d_plugins.scenes import two_videos

    effects = two_videos.CaptureEffects(blur_samples=3)
    objects, videos, _ = two_videos.two_videos_scene("bunny", 96, 36, 4, 50.0, 0, 30.0, effects)
    frames = [two_videos.render_video_frame(objects, f) for f in videos[0]]
    decoded = []
    for k in range(3):
        path = write_h264(tmp_path / f"v{k}.mp4", frames, 30.0)
        with av.open(str(path)) as container:
            decoded.append(np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)]))
    assert decoded[0].shape == (36, 96, 96, 3)
    assert all(np.array_equal(decoded[0], d) for d in decoded[1:])


def test_manipulate_video_is_h264(tmp_path, one_torch_thread):
    """``prob3d-manipulate ... --video`` writes a browser-playable rgb.mp4 (it was OpenCV's mp4v before)."""
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.scenes.generate import ObjectRemovalOptions, generate
    from prob3d_plugins.scripts import manipulate

    scene = tmp_path / "scene"
    generate(ObjectRemovalOptions(out=scene, resolution=22, num_train=4, num_eval=3, progress=False))
    config = copy.deepcopy(all_methods["disentangled-nerf-small"])
    config.pipeline.datamanager.data = scene
    config.pipeline.datamanager.train_num_rays_per_batch = config.pipeline.datamanager.eval_num_rays_per_batch = 128
    config.max_num_iterations = config.steps_per_save = 2
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10_000
    config.machine.device_type, config.vis, config.output_dir = "cpu", "tensorboard", tmp_path / "runs"
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    out, run = tmp_path / "remove", str(config.get_base_dir() / "config.yml")
    argv = ["remove", "--load-config", run, "--output-dir", str(out)]
    assert manipulate.main([*argv, "--video", "--fps", "12", "--max-frames", "3", "--no-progress"]) == 0
    info = _video_info(out / "rgb.mp4")
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert info["frames"] == 3 and info["size"] == (22, 22) and float(info["rate"]) == 12.0


# ---- colour bars ----------------------------------------------------------------------------------------------------


def _colorbar_labels(fig) -> list[str]:
    """Labels of the figure's colour-bar axes (axes that carry a colour bar's long axis)."""
    return [ax.get_ylabel() for ax in fig.axes if getattr(ax, "_colorbar", None) is not None]


def test_map_figure_has_a_labelled_colour_bar_and_extra_width(tmp_path):
    from prob3d_plugins.common.figures import map_figure, save_map

    image = np.linspace(0.0, 2.0, 16 * 16).reshape(16, 16)
    fig = map_figure(image, "depth std (scene units)")
    assert _colorbar_labels(fig) == ["depth std (scene units)"]
    bar = fig.axes[0].images[0]
    assert bar.get_clim() == (0.0, 2.0)
    path = save_map(tmp_path / "m.png", image, "depth std (scene units)", vmax=1.0)
    width, height = Image.open(path).size
    assert width > height * 1.2  # a square map plus its colour bar


def test_eval_table_panel_has_two_labelled_colour_bars():
    from prob3d_plugins.protocol.tables import ERROR_LABEL, VISIBILITY_LABEL, panel_figure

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
    from prob3d_plugins.protocol.evaluate import protocol_images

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

    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig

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
    from prob3d_plugins.scenes.generate import StaticOptions, generate

    scene = tmp_path / "scene"
    generate(StaticOptions(out=scene, resolution=24, num_train=4, num_eval=2, progress=False))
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
        img = np.asarray(Image.open(renders / "eval_img_0000.png"))
        assert (img[:, :24] == a["gt_rgb"]).all() and (img[:, 24:] == a["rgb"]).all()
        mask = np.asarray(Image.open(renders / "eval_mask_0000.png"))
        assert ((mask[..., 0] == 255) == a["mask"]).all()

    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    pipeline.config.eval_save_arrays = False  # PNGs only
    assert pipeline.get_average_eval_image_metrics(output_path=tmp_path / "pngs", get_std=True)["coverage"] >= 0
    assert len(list((tmp_path / "pngs").glob("eval_*.png"))) == 10
    assert not (tmp_path / "pngs" / "protocol_renders").exists()


# ---- benchmark figures from their results ---------------------------------------------------------------------------

REPO = Path(__file__).resolve().parents[1]


def _bar_heights(ax) -> list[float]:
    return [p.get_height() for p in ax.patches]


def test_table53_figure_from_a_fake_table(tmp_path, monkeypatch):
    from prob3d_plugins.protocol import tables as bench

    drawn = {}
    monkeypatch.setattr(
        "prob3d_plugins.common.figures.save_figure", lambda fig, path: drawn.setdefault("fig", fig) and path
    )
    rows = {
        "nerfacto": {"psnr": 13.0, "ssim": 0.4, "depth_mse": 0.3, "normals_mean": 80.0, "coverage": 0.7},
        "+vis+DSDS": {"psnr": 16.5, "ssim": 0.55, "depth_mse": 0.01, "normals_mean": 50.0, "coverage": None},
    }
    bench.table53_figure(rows, tmp_path / "t.png", "fake")
    axes = drawn["fig"].axes
    assert [ax.get_title() for ax in axes] == [label for _, label, _ in bench.TABLE53_PANELS]
    assert _bar_heights(axes[0]) == [13.0, 16.5] and axes[2].get_yscale() == "log"
    assert _bar_heights(axes[4])[0] == 0.7 and np.isnan(_bar_heights(axes[4])[1])  # None: no bar


def test_table53_figure_reads_the_tables_eval_table_writes(tmp_path):
    from prob3d_plugins.protocol import tables as bench

    md = tmp_path / "results.md"
    md.write_text(
        "# run\n\n| Method | PSNR ↑ | SSIM ↑ | Depth ↓ | Coverage ↑ |\n| --- | ---: | ---: | ---: | ---: |\n"
        "| nerfacto | 13.05 | 0.4048 | 0.2843 | 0.690 |\n| +vis | 12.32 | - | 0.3223 | 0.718 |\n"
    )
    rows, heading = bench.table_rows(md)
    assert heading == "run" and list(rows) == ["nerfacto", "+vis"]
    assert rows["nerfacto"] == {"psnr": 13.05, "ssim": 0.4048, "depth_mse": 0.2843, "coverage": 0.69}
    assert rows["+vis"]["ssim"] is None
    with pytest.raises(bench.TableError, match="1 table"):
        bench.table_rows(md, index=1)
    # the benchmark's ``figure`` draws them as a program (run, not imported)
    done = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "nerfbusters_benchmark.py"), "figure", "--table", str(md)],
        capture_output=True,
        text=True,
        check=False,
    )
    out = md.with_suffix(".png")
    assert done.returncode == 0 and f"wrote {out}" in done.stdout, done.stderr[-2000:]
    assert Image.open(out).size[0] > Image.open(out).size[1]
    done = subprocess.run(
        [
            sys.executable,
            str(REPO / "benchmarks" / "nerfbusters_benchmark.py"),
            "figure",
            "--table",
            str(md),
            "--index",
            "1",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert (
        done.returncode == 1 and done.stderr.strip().splitlines()[-1].startswith("error:") and "1 table" in done.stderr
    )


def test_kplanes_training_figure_from_fake_results_and_markdown(tmp_path):
    from prob3d_plugins.kplanes import benchmark_results as bench

    text = (
        "## peers (device cpu, budget 100.0 s, rays 1024)\n\n"
        "| method | PSNR | SSIM | iters | it/s | train s |\n|---|---|---|---|---|---|\n"
        "| kplanes-explicit | 34.21 | 0.9923 | 889 | 8.87 | 100.06 |\n| nerfacto | 19.32 | - | 44 | 0.4296 | 100.10 |\n\n"
        "## throughput (device cpu)\n\n| what | points/s |\n|---|---|\n| ours | 9.38e+04 |\n"
    )
    sections = bench.sections_from_markdown(text)
    assert list(sections) == ["peers"]
    assert sections["peers"][0] == {
        "run": "kplanes-explicit",
        "psnr": 34.21,
        "ssim": 0.9923,
        "iterations": 889.0,
        "train_s": 100.06,
    }
    assert sections["peers"][1]["ssim"] is None
    path = bench.training_figure(sections, tmp_path / "peers.png", "fake")
    assert Image.open(path).size[0] > 100


def test_uncertainty_summary_figure_from_a_fake_results_dict(tmp_path, monkeypatch):
    from prob3d_plugins.laplace import figures as bench

    drawn = {}
    monkeypatch.setattr(
        "prob3d_plugins.common.figures.save_figure", lambda fig, path: drawn.setdefault("fig", fig) and path
    )
    results = {
        "a / m": {"depth": {"ours": {"ause": 0.05, "spearman": 0.4}, "ensemble2": {"ause": 0.09, "spearman": 0.1}}},
        "b / m": {"depth": {"ours": {"ause": 0.1, "spearman": 0.2}, "ensemble3": {"ause": 0.11, "spearman": -0.1}}},
    }
    bench.summary_figure(results, tmp_path / "s.png")
    ause, spearman = drawn["fig"].axes[:2]
    assert ause.get_legend_handles_labels()[1] == ["ours", "ensemble"]  # ensembleN of any size is one bar kind
    assert _bar_heights(ause) == [0.05, 0.1, 0.09, 0.11] and _bar_heights(spearman) == [0.4, 0.2, 0.1, -0.1]


def test_kplanes_suite_merge_joins_processes_and_budgets(tmp_path):
    from prob3d_plugins.kplanes import benchmark_results as bench

    def result(psnr: float, train_s: float) -> dict:
        curve = [{"train_s": train_s / 2, "psnr": psnr - 1}, {"train_s": train_s, "psnr": psnr}]
        return {"psnr": psnr, "ssim": 0.5, "iterations": 10, "train_s": train_s, "curve": curve}

    def payload(budget: float, scenes: dict) -> dict:
        if budget == 450.0:  # a suite-b*-partial.json: no settings, each run holds its budget
            return {"results": {s: {m: dict(r, budget_s=budget) for m, r in rs.items()} for s, rs in scenes.items()}}
        return {"settings": {"budget_s": str(budget)}, "results": scenes}

    files = []
    for i, (budget, scenes) in enumerate(
        [
            (100.0, {"s1": {"a": result(20, 100), "b": result(18, 100)}}),
            (100.0, {"s2": {"a": result(10, 100), "b": result(14, 100)}}),
            (450.0, {"s1": {"a": result(25, 450), "b": result(20, 450)}, "s2": {"a": result(12, 450)}}),
        ]
    ):
        files.append(tmp_path / f"in{i}.json")
        files[-1].write_text(json.dumps(payload(budget, scenes)))
    out = tmp_path / "merged" / "suite.md"
    bench.merge_suites(files, out, "t")
    text = out.read_text()
    budget100, budget450 = text.split("## Budget 450 s")
    assert "| **mean of 2** | 15.00 / 0.500 | 16.00 / 0.500 |" in budget100
    assert "| scenes won (PSNR) | 1 | 1 |" in budget100
    # s2 lacks method b at 450 s, so the mean covers s1 only
    assert "| **mean of 1** | 25.00 / 0.500 | 20.00 / 0.500 |" in budget450
    assert Image.open(out.with_suffix(".png")).size[0] > 100
    merged = json.loads(out.with_suffix(".json").read_text())
    assert sorted(merged["by_budget"]) == ["100", "450"]
    # the cross-budget figure averages the scenes complete at every budget (s1 only), not 2 scenes then 1
    import matplotlib.pyplot as plt

    seen = {}
    real_savefig = plt.Figure.savefig

    def spy(fig, *args, **kwargs):
        seen.update(
            {line.get_label(): list(line.get_ydata()) for line in fig.axes[0].lines if line.get_marker() == "o"}
        )
        return real_savefig(fig, *args, **kwargs)

    plt.Figure.savefig = spy
    try:
        bench.plot_budgets(merged["by_budget"], ["a", "b"], tmp_path / "p.png", "t")
    finally:
        plt.Figure.savefig = real_savefig
    assert seen == {
        "a (mean of the 1 scenes run at every budget)": [20.0, 25.0],
        "b (mean of the 1 scenes run at every budget)": [18.0, 20.0],
    }
