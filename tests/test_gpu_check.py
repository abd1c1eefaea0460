"""The prepared device check keeps working: its CPU quick mode runs every check and writes one JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_gpu_check_quick_on_cpu_writes_every_check(tmp_path: Path) -> None:
    out = tmp_path / "gpu_check.json"
    cmd = ["bash", str(REPO / "benchmarks" / "gpu_check.sh"), "--device", "cpu", "--quick", "--out", str(out)]
    cmd += ["--work-dir", str(tmp_path / "work")]
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
    }
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    doc = json.loads(out.read_text())
    failed = {k: v.get("error") for k, v in doc["checks"].items() if not v.get("ok")}
    assert proc.returncode == 0 and doc["ok"], (failed, proc.stderr[-2000:])
    assert set(doc["checks"]) == {"parity", "kplanes", "dsds", "posterior"}
    assert doc["device"] == "cpu" and doc["quick"] is True
    parity = doc["checks"]["parity"]
    assert parity["kplanes_density_max_abs_diff"] == 0.0 and parity["cube_prior_sign_agreement"] == 1.0
    assert doc["checks"]["kplanes"]["it_per_s"] > 0 and doc["checks"]["dsds"]["num_cubes"] == 4
    assert doc["checks"]["posterior"]["ddim_steps"] == 3 and doc["checks"]["posterior"]["seconds_per_sample"] > 0


def test_gpu_check_refuses_cuda_without_cuda(tmp_path: Path) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("checks a machine without CUDA")
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--out", str(tmp_path / "x.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode != 0 and "CUDA is not available" in proc.stderr and not (tmp_path / "x.json").exists()
