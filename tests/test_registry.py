"""nerfstudio discovers our plugins through its entry points, and our parser reads the shipped demo scene."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


def test_nerfstudio_discovers_the_dataparser():
    from nerfstudio.plugins.registry_dataparser import discover_dataparsers

    from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig

    found, descriptions = discover_dataparsers()
    assert isinstance(found["prob3d-scene"], Prob3dSceneDataParserConfig)
    assert "prob3d-make-scene" in descriptions["prob3d-scene"]


def test_ns_cli_lists_the_dataparser_in_a_fresh_process():
    """The real import order of ns-train (method configs -> dataparser configs -> our entry point) works."""
    code = (
        "from nerfstudio.configs.dataparser_configs import all_dataparsers;"
        "from nerfstudio.configs.method_configs import all_methods;"
        "assert 'prob3d-scene' in all_dataparsers, sorted(all_dataparsers);"
        "assert 'nerfacto' in all_methods; print('ok')"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("ok")


def test_prob3d_scene_parser_reads_the_demo_with_ground_truth():
    from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig

    parser = Prob3dSceneDataParserConfig(data=DEMO).setup()
    train = parser.get_dataparser_outputs("train")
    test = parser.get_dataparser_outputs("test")
    assert len(train.image_filenames) == 32 and len(test.image_filenames) == 8
    meta = test.metadata
    assert meta["depth_convention"] == "z" and meta["depth_unit_scale_factor"] == 1.0
    assert [p.stem for p in meta["normal_filenames"]] == [p.stem for p in test.image_filenames]
    normals = np.load(meta["normal_filenames"][0])
    assert normals.shape == (64, 64, 3)
    assert all(p.is_file() for p in meta["foreground_mask_filenames"])
    assert "background_filenames" not in meta
