"""A real package: the wheel carries the shipped assets and the installed package finds them where it lives."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from prob3d_plugins.common import assets

REPO = Path(__file__).resolve().parents[1]


def test_assets_resolve_in_the_checkout_and_through_the_env_var(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv(assets.DATA_ENV_VAR, raising=False)
    assert assets.asset_path(assets.CUBE_PRIOR).resolve() == (REPO / "data" / "cube_prior").resolve()
    assert (assets.asset_path(assets.DEMO_SCENE) / "transforms.json").is_file()
    monkeypatch.setenv(assets.DATA_ENV_VAR, str(tmp_path))
    with pytest.raises(assets.AssetMissingError, match="PROB3D_DATA") as err:
        assets.asset_path(assets.CUBE_PRIOR)
    assert "\n" not in str(err.value)


def test_wheel_holds_the_assets_and_the_installed_package_finds_them(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip"]
    build = subprocess.run(
        [*pip, "wheel", "--no-deps", "-q", str(REPO), "-w", str(wheels)], capture_output=True, text=True, timeout=600
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("prob3d-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in (
        "prob3d_plugins/data/cube_prior/prob3d_cube_prior.json",
        "prob3d_plugins/data/cube_prior/unet/config.json",
        "prob3d_plugins/data/cube_prior/unet/diffusion_pytorch_model.safetensors",
        "prob3d_plugins/data/cube_prior/scheduler/scheduler_config.json",
        "prob3d_plugins/data/demo/transforms.json",
        "prob3d_plugins/data/README.md",
        "prob3d_plugins/common/assets.py",
    ):
        assert needed in names, needed
    assert not any(n.startswith(("tests/", "benchmarks/")) for n in names)
    target = tmp_path / "site"
    install = subprocess.run(
        [*pip, "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert install.returncode == 0, install.stderr[-2000:]
    # -S: no site-packages, so neither the checkout's editable install nor anything else can answer
    probe = "from prob3d_plugins import assets; print(assets.asset_path(assets.CUBE_PRIOR))"
    env = {k: v for k, v in os.environ.items() if k != assets.DATA_ENV_VAR}
    env["PYTHONPATH"] = str(target)
    found = subprocess.run(
        [sys.executable, "-S", "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120
    )
    assert found.returncode == 0, found.stderr[-2000:]
    path = Path(found.stdout.strip())
    assert path.is_dir() and path.resolve().is_relative_to(target.resolve())
    weights = Path("unet") / "diffusion_pytorch_model.safetensors"
    assert (path / weights).read_bytes() == (REPO / "data" / "cube_prior" / weights).read_bytes()


def test_saved_nerfbusters_config_records_no_install_path() -> None:
    import yaml
    from prob3d_plugins.method_configs.nerfbusters import nerfbusters_small_method

    text = yaml.dump(nerfbusters_small_method.config)
    assert "cube_prior" not in text and str(REPO) not in text
    assert nerfbusters_small_method.config.pipeline.model.prior_checkpoint is None  # the shipped prior, by name
