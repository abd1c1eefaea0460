"""The protocol end to end: 2-iteration runs on the demo scene through nerfstudio's Trainer, then
prob3d-eval-protocol (nerfacto), ns-eval (our K-Planes, agreeing with prob3d-eval-protocol), prob3d-eval-table and
prob3d-pseudo-gt."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
from prob3d_plugins.protocol.metrics import PROTOCOL_KEYS

KEYS = [k for k in PROTOCOL_KEYS if not k.startswith("lpips")]  # no LPIPS backbone offline


def _train(config) -> Path:
    """Train ``config`` to the end and save its ``config.yml``; returns that file."""
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    return config.get_base_dir() / "config.yml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_config) -> dict[str, Path]:
    from prob3d_plugins.scripts.make_scene import main as make_scene

    root = tmp_path_factory.mktemp("protocol_runs")
    scene = root / "scene"
    argv = [
        "static",
        "--output-dir",
        str(scene),
        "--resolution",
        "24",
        "--num-train",
        "6",
        "--num-eval",
        "3",
        "--no-progress",
    ]
    assert make_scene(argv) == 0
    parser = NerfbustersDataParserConfig()
    options = dict(dataparser=parser, mixed_precision=None, experiment_name="demo")
    runs = {
        "nerfacto": _train(tiny_config("nerfacto", scene, root, 2, **options)),
        "kplanes-small": _train(
            tiny_config("kplanes-small", scene, root, 2, **options, eval_chunk=None, torch_implementation=False)
        ),
    }
    return {**runs, "scene": scene}


def test_eval_protocol_on_nerfacto_writes_every_key(runs, tmp_path):
    from prob3d_plugins.scripts.eval_protocol import main as eval_protocol

    out = tmp_path / "nerfacto.json"
    assert (
        eval_protocol(
            ["--load-config", str(runs["nerfacto"]), "--output-path", str(out)]
            + ["--render-output-path", str(tmp_path / "r")]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["method_name"] == "nerfacto" and data["protocol"]["ground_truth"] == "exact"
    for key in KEYS:
        assert key in data["results"] and f"{key}_std" in data["results"], key
    assert 0.0 <= data["results"]["coverage"] <= 1.0
    assert "NaN" not in out.read_text()
    assert len(list(Path(data["protocol"]["renders_dir"]).glob("*.npz"))) == 3


def test_ns_eval_of_our_method_agrees_with_eval_protocol(runs, tmp_path):
    from nerfstudio.scripts.eval import ComputePSNR

    from prob3d_plugins.scripts.eval_protocol import main as eval_protocol

    ns_json, ours_json = tmp_path / "ns.json", tmp_path / "ours.json"
    ComputePSNR(load_config=runs["kplanes-small"], output_path=ns_json, render_output_path=tmp_path / "ns_r").main()
    assert eval_protocol(["--load-config", str(runs["kplanes-small"]), "--output-path", str(ours_json)]) == 0
    ns, ours = json.loads(ns_json.read_text())["results"], json.loads(ours_json.read_text())["results"]
    for key in KEYS:  # ns-eval writes an undefined metric as NaN, prob3d-eval-protocol as null
        theirs, mine = (float("nan") if v is None else v for v in (ns[key], ours[key]))
        assert theirs == pytest.approx(mine, rel=1e-5, abs=1e-6, nan_ok=True), key
    assert len(list((tmp_path / "ns_r" / "protocol_renders").glob("*.npz"))) == 3

    from prob3d_plugins.scripts.eval_table import main as eval_table

    nerfacto_json = tmp_path / "nerfacto.json"
    assert eval_protocol(["--load-config", str(runs["nerfacto"]), "--output-path", str(nerfacto_json)]) == 0
    table = tmp_path / "table.md"
    argv = [
        f"nerfacto={nerfacto_json}",
        str(ns_json),
        "--output-path",
        str(table),
        "--panels",
        str(tmp_path / "panels"),
    ]
    assert eval_table([*argv, "--renders", f"kplanes-small={tmp_path / 'ns_r'}"]) == 0
    md = (tmp_path / "table.md").read_text().splitlines()
    assert md[0].startswith("| Method | PSNR ↑ | SSIM ↑ |") and "Coverage ↑" in md[0]
    assert md[2].startswith("| nerfacto |") and md[3].startswith("| kplanes-small |") and len(md) == 4
    csv_rows = (tmp_path / "table.csv").read_text().splitlines()
    assert csv_rows[0].startswith("method,psnr,psnr_std,ssim") and len(csv_rows) == 3
    panels = sorted((tmp_path / "panels" / "kplanes-small").glob("*.png"))
    assert len(panels) == 3  # nerfacto's row has no per-image arrays: skipped with a message
    from PIL import Image

    width, height = Image.open(panels[0]).size
    assert width > 4 * height  # four square maps side by side, two of them with a colour bar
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


def test_eval_protocol_scores_one_run_against_exact_or_pseudo_gt_on_request(runs, tmp_path, capsys):
    """``--ground-truth pseudo`` overrides the run's own choice (exact on a toy scene); without a pseudo-GT folder
    it is a one-line error, and ``exact`` keeps the exact GT even when a pseudo-GT folder exists."""
    from prob3d_plugins.scripts.eval_protocol import main as eval_protocol
    from prob3d_plugins.scripts.pseudo_gt import main as pseudo_gt

    scene, config = runs["scene"], str(runs["nerfacto"])
    out = tmp_path / "p.json"
    assert eval_protocol(["--load-config", config, "--output-path", str(out), "--ground-truth", "pseudo"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no pseudo-ground truth" in err[0] and "prob3d-pseudo-gt" in err[0]
    try:
        argv = ["--data", str(scene), "--ground-truth", "pseudo", "--load-config", config, "--no-progress"]
        assert pseudo_gt(argv) == 0
        for choice, source in (("pseudo", "pseudo (nerfacto)"), ("exact", "exact"), ("config", "exact")):
            assert eval_protocol(["--load-config", config, "--output-path", str(out), "--ground-truth", choice]) == 0
            assert json.loads(out.read_text())["protocol"]["ground_truth"] == source
    finally:
        shutil.rmtree(scene / "pseudo_gt", ignore_errors=True)


def _json(path: Path, method: str, results: dict) -> Path:
    path.write_text(json.dumps({"method_name": method, "results": results}))
    return path


def test_eval_table_averages_per_frame_then_over_scenes(tmp_path):
    """Two scenes per row: each JSON holds its per-frame means; the row is their mean over scenes (not a mean over
    all frames pooled, which would weight the scene with more frames more)."""
    from prob3d_plugins.scripts.eval_table import main as eval_table

    a1 = _json(tmp_path / "a1.json", "x", {"psnr": 10.0, "psnr_std": 1.0, "coverage": 0.5, "ssim": None})
    a2 = _json(tmp_path / "a2.json", "x", {"psnr": 20.0, "psnr_std": 2.0, "coverage": 1.0, "ssim": None})
    b1 = _json(tmp_path / "b1.json", "y", {"psnr": 30.0, "coverage": 0.25, "ssim": 0.5})
    out = tmp_path / "table"
    assert eval_table([f"dsds={a1}", f"dsds={a2}", f"plain={b1}", "--output-path", str(out)]) == 0
    md = (tmp_path / "table.md").read_text().splitlines()
    assert md[2].startswith("| dsds | 15.00 | – |") and md[3].startswith("| plain | 30.00 | 0.5000 |")
    assert len(md) == 4
    import csv

    rows = list(csv.DictReader((tmp_path / "table.csv").read_text().splitlines()))
    assert rows[0]["method"] == "dsds" and float(rows[0]["coverage"]) == pytest.approx(0.75)
    assert float(rows[0]["psnr_std"]) == pytest.approx(7.0710678, rel=1e-6)  # spread over the two scenes
    assert rows[0]["scenes"] == "2" and rows[1]["scenes"] == "1" and rows[0]["ssim"] == ""


@pytest.mark.parametrize(
    "content",
    [
        {"results": {"fps": 3.0, "num_rays_per_sec": 10.0}},
        {"results": {}},
        {"transform": [[1, 0, 0, 0]], "scale": 1},
        [],
    ],
    ids=["no-table-metric", "empty-results", "other-json", "list"],
)
def test_eval_table_refuses_a_json_that_is_not_a_protocol_result(tmp_path, capsys, content):
    """Exit status 2 and one line naming the file, no table written (it used to exit 0 with an empty table)."""
    from prob3d_plugins.scripts.eval_table import main as eval_table

    good = _json(tmp_path / "good.json", "x", {"psnr": 20.0})
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(content))
    capsys.readouterr()
    assert eval_table([str(good), str(bad), "--output-path", str(tmp_path / "table")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prob3d-eval-table: error: ") and str(bad) in err and "\n" not in err, err
    assert not (tmp_path / "table.md").exists()


def test_result_file_writes_null_and_says_why_when_nothing_is_covered(tmp_path):
    from prob3d_plugins.protocol.evaluate import write_eval_json

    path = tmp_path / "r.json"
    results = {"psnr": float("nan"), "psnr_std": float("nan"), "coverage": 0.0, "coverage_std": 0.0}
    write_eval_json(path, "e", "m", None, results, {"ground_truth": "exact"})
    text = path.read_text()
    assert "NaN" not in text
    data = json.loads(text)
    assert data["results"]["psnr"] is None and data["results"]["coverage"] == 0.0
    assert "no evaluation pixel was covered" in data["protocol"]["note"] and "psnr" in data["protocol"]["note"]
    write_eval_json(path, "e", "m", None, {"psnr": 20.0}, {})
    assert "note" not in json.loads(path.read_text())["protocol"]


def test_a_model_scored_against_its_own_pseudo_gt_is_perfect(runs, tmp_path, monkeypatch, capsys):
    """Round trip: prob3d-pseudo-gt renders a run's depth/normals/visibility, the parser reads them back as the
    ground truth, and the same run scores depth MSE ~0 and normal angle ~0, with the visibility the protocol itself
    computes from those points. (The 2-step run is nearly empty, so its accumulation is forced to 1 and its depth
    into the scene: the round trip tests the conventions, not the model.)"""
    import torch
    from nerfstudio.data.datasets.base_dataset import InputDataset
    from nerfstudio.models.nerfacto import NerfactoModel
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.protocol.evaluate import ProtocolEvaluator
    from prob3d_plugins.protocol.visibility import frustum_visibility_counts
    from prob3d_plugins.scripts.pseudo_gt import main as pseudo_gt

    original = NerfactoModel.get_outputs_for_camera

    def solid(self, camera, obb_box=None):
        out = original(self, camera, obb_box)
        depth = out["expected_depth"].clamp(0.3, 1.5)
        return {**out, "depth": depth, "accumulation": torch.ones_like(out["accumulation"])}

    monkeypatch.setattr(NerfactoModel, "get_outputs_for_camera", solid)
    data = tmp_path / "scene"
    shutil.copytree(runs["scene"], data)
    assert pseudo_gt(["--data", str(data), "--ground-truth", "pseudo", "--load-config", str(runs["nerfacto"])]) == 0
    printed = capsys.readouterr().out
    assert "--pipeline.model.camera-optimizer.mode off" in printed  # this run refines poses: the warning names the flag
    assert "--pipeline.model.predict-normals True" in printed
    _, pipeline, _, _ = eval_setup(runs["nerfacto"], test_mode="test")
    parser = NerfbustersDataParserConfig(data=data, ground_truth="pseudo").setup()
    dataset = InputDataset(parser.get_dataparser_outputs("test"))
    evaluator = ProtocolEvaluator(dataset, "cpu", use_lpips=False)
    assert evaluator.meta["source"] == "pseudo (nerfacto)"
    for i in range(len(dataset)):
        outputs = pipeline.model.get_outputs_for_camera(dataset.cameras[i : i + 1])
        metrics, _ = evaluator.evaluate_image(i, outputs, dataset[i]["image"])
        assert metrics["coverage"] > 0 and metrics["depth_mse"] < 1e-8, metrics
        assert metrics["normals_mean"] < 0.5 and metrics["normals_30"] == 1.0
        gt = evaluator.ground_truth(i)
        recount = frustum_visibility_counts(gt["origins"] + gt["directions"] * gt["depth"], evaluator.training_cameras)
        assert torch.equal(gt["visibility"], recount.to(gt["visibility"].dtype))


def test_pseudo_gt_trains_with_the_paper_settings_by_default(tmp_path, monkeypatch):
    from prob3d_plugins.protocol import pseudo_gt

    calls = []
    monkeypatch.setattr(pseudo_gt.shutil, "which", lambda name: "/bin/true")
    monkeypatch.setattr(pseudo_gt.subprocess, "run", lambda cmd, check: calls.append(cmd))
    args = pseudo_gt.PseudoGTArgs(data=tmp_path, train_method="nerfacto")
    pseudo_gt.train_pseudo_gt_model(args, tmp_path / "m")
    cmd = " ".join(calls[-1])
    assert "--pipeline.model.predict-normals True --pipeline.model.camera-optimizer.mode off" in cmd
    no_paper = pseudo_gt.PseudoGTArgs(data=tmp_path, train_method="nerfacto", paper_settings=False)
    pseudo_gt.train_pseudo_gt_model(no_paper, tmp_path)
    assert "camera-optimizer" not in " ".join(calls[-1])
