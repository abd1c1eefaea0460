"""The protocol end to end: 2-iteration runs on the demo scene through nerfstudio's Trainer, then
prob3d-eval-protocol (nerfacto), ns-eval (our K-Planes, agreeing with prob3d-eval-protocol), prob3d-eval-table and
prob3d-pseudo-gt."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
from nerfstudio.configs.method_configs import all_methods

from prob3d_plugins.dataparsers.nerfbusters_data import NerfbustersDataParserConfig
from prob3d_plugins.evaluation.protocol_metrics import PROTOCOL_KEYS

KEYS = [k for k in PROTOCOL_KEYS if k != "lpips"]  # no LPIPS backbone offline


def _train(method: str, data: Path, out: Path, iterations: int = 2) -> Path:
    config = copy.deepcopy(all_methods[method])
    dm = config.pipeline.datamanager
    dm.dataparser, dm.data = NerfbustersDataParserConfig(), data
    dm.train_num_rays_per_batch = dm.eval_num_rays_per_batch = 256
    if method == "nerfacto":
        config.pipeline.model.implementation = "torch"
        config.pipeline.model.eval_num_rays_per_chunk = 4096
    config.max_num_iterations = iterations
    config.steps_per_save = iterations
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10_000
    config.machine.device_type = "cpu"
    config.vis = "tensorboard"
    config.output_dir = out
    config.experiment_name = "demo"
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    return config.get_base_dir() / "config.yml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("protocol_runs")
    scene = root / "scene"
    argv = ["static", "--out", str(scene), "--resolution", "24", "--num-train", "6", "--num-eval", "3", "--no-progress"]
    assert make_scene(argv) == 0
    runs = {m: _train(m, scene, root) for m in ("nerfacto", "kplanes-small")}
    return {**runs, "scene": scene}


def test_eval_protocol_on_nerfacto_writes_every_key(runs, tmp_path):
    from prob3d_plugins.scripts.eval_protocol import main as eval_protocol

    out = tmp_path / "nerfacto.json"
    assert (
        eval_protocol(
            ["--load-config", str(runs["nerfacto"]), "--output-path", str(out), "--renders", str(tmp_path / "r")]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["method_name"] == "nerfacto" and data["protocol"]["ground_truth"] == "exact"
    for key in KEYS:
        assert key in data["results"] and f"{key}_std" in data["results"], key
    assert 0.0 <= data["results"]["coverage"] <= 1.0
    assert len(list(Path(data["protocol"]["renders_dir"]).glob("*.npz"))) == 3


def test_ns_eval_of_our_method_agrees_with_eval_protocol(runs, tmp_path):
    from nerfstudio.scripts.eval import ComputePSNR

    from prob3d_plugins.scripts.eval_protocol import main as eval_protocol

    ns_json, ours_json = tmp_path / "ns.json", tmp_path / "ours.json"
    ComputePSNR(load_config=runs["kplanes-small"], output_path=ns_json, render_output_path=tmp_path / "ns_r").main()
    assert eval_protocol(["--load-config", str(runs["kplanes-small"]), "--output-path", str(ours_json)]) == 0
    ns, ours = json.loads(ns_json.read_text())["results"], json.loads(ours_json.read_text())["results"]
    for key in KEYS:
        assert ns[key] == pytest.approx(ours[key], rel=1e-5, abs=1e-6), key
    assert len(list((tmp_path / "ns_r" / "protocol_renders").glob("*.npz"))) == 3

    from prob3d_plugins.scripts.eval_table import main as eval_table

    nerfacto_json = tmp_path / "nerfacto.json"
    assert eval_protocol(["--load-config", str(runs["nerfacto"]), "--output-path", str(nerfacto_json)]) == 0
    table = tmp_path / "table"
    argv = [f"nerfacto={nerfacto_json}", str(ns_json), "--out", str(table), "--panels", str(tmp_path / "panels")]
    assert eval_table([*argv, "--renders", f"kplanes-small={tmp_path / 'ns_r'}"]) == 0
    md = (tmp_path / "table.md").read_text().splitlines()
    assert md[0].startswith("| Method | PSNR ↑ | SSIM ↑ |") and "Coverage ↑" in md[0]
    assert md[2].startswith("| nerfacto |") and md[3].startswith("| kplanes-small |") and len(md) == 4
    csv_rows = (tmp_path / "table.csv").read_text().splitlines()
    assert csv_rows[0].startswith("method,psnr,psnr_std,ssim") and len(csv_rows) == 3
    panels = sorted((tmp_path / "panels" / "kplanes-small").glob("*.png"))
    assert len(panels) == 3  # nerfacto's row has no per-image arrays: skipped with a message
    from PIL import Image

    assert Image.open(panels[0]).size == (4 * 24, 24)
    assert eval_table([str(tmp_path / "missing.json")]) == 2


def test_pseudo_gt_keeps_exact_gt_and_renders_pseudo_gt_on_request(runs, tmp_path, capsys):
    from prob3d_plugins.scripts.pseudo_gt import main as pseudo_gt

    data = tmp_path / "scene"
    shutil.copytree(runs["scene"], data)
    assert pseudo_gt(["--data", str(data)]) == 0
    assert "exact depth and normals" in capsys.readouterr().out and not (data / "pseudo_gt").exists()
    argv = ["--data", str(data), "--ground-truth", "pseudo", "--load-config", str(runs["nerfacto"])]
    assert pseudo_gt(argv) == 0
    assert len(list((data / "pseudo_gt" / "depths").glob("frame_eval_*.npy"))) == 3
    assert len(list((data / "pseudo_gt" / "visibility").glob("*.npy"))) == 3
    parsed = NerfbustersDataParserConfig(data=data, ground_truth="pseudo").setup().get_dataparser_outputs("test")
    assert parsed.metadata["two_video_protocol"]["source"] == "pseudo (nerfacto)"
    assert pseudo_gt(argv) == 2
    assert "already exists" in capsys.readouterr().err
