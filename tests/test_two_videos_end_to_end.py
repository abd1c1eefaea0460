"""END-TO-END (slow: 4 min on the shared 2-core CPU, up to 12 min when it is busy): the real-capture recipe of
``docs/methods/protocol.md``, run as written.

Two tiny hand-held .mp4 videos (96 px, 36 + 24 frames) -> poses for both in one pycolmap reconstruction ->
a pseudo-GT model on both videos -> prob3d-pseudo-gt -> kplanes-small on the training video -> ns-eval and
prob3d-eval-protocol -> prob3d-eval-table. The commands are read from that page's block between
``<!-- two-video-recipe -->`` markers, so the docs and this test cannot drift apart; each runs in-process through the
same entry point as its console script. PATH holds only the virtual environment, so no system COLMAP or ffmpeg can
be used: decoding is PyAV's bundled ffmpeg and poses are pycolmap's.
"""

from __future__ import annotations

import json
import re
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest

RECIPE_PAGE = Path(__file__).resolve().parents[1] / "docs" / "methods" / "protocol.md"

pytestmark = pytest.mark.slow  # the whole recipe, minutes


def recipe() -> list[list[str]]:
    """The commands of the two-video recipe in ``docs/methods/protocol.md``, split like a shell would."""
    text = RECIPE_PAGE.read_text()
    block = re.search(r"<!-- two-video-recipe -->\s*```bash\n(.*?)```\s*<!-- /two-video-recipe -->", text, re.S)
    assert block is not None, "docs/methods/protocol.md lost its two-video recipe block"
    return [shlex.split(line) for line in block.group(1).splitlines() if line.strip()]


def run_command(argv: list[str]) -> None:
    """Run one recipe line through its console script's entry point, in this process."""
    name, args = argv[0], argv[1:]
    if name == "ns-train":
        import tyro
        from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion
        from nerfstudio.scripts.train import main as train

        train(tyro.cli(AnnotatedBaseConfigUnion, args=args))
        return
    if name == "ns-eval":
        import tyro
        from nerfstudio.scripts.eval import ComputePSNR

        tyro.cli(ComputePSNR, args=args).main()
        return
    from prob3d_plugins.scripts import eval_protocol, eval_table, make_scene, process_two_videos, pseudo_gt

    mains = {
        "prob3d-make-scene": make_scene.main,
        "prob3d-process-two-videos": process_two_videos.main,
        "prob3d-pseudo-gt": pseudo_gt.main,
        "prob3d-eval-protocol": eval_protocol.main,
        "prob3d-eval-table": eval_table.main,
    }
    assert name in mains, f"the recipe uses {name}, which this test does not know how to run"
    assert mains[name](args) == 0, " ".join(argv)


def test_readme_recipe_from_two_mp4_files_to_a_table(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", str(Path(sys.executable).parent))  # no system colmap / ffmpeg reachable
    commands = recipe()
    assert [c[0] for c in commands][:2] == ["prob3d-make-scene", "prob3d-process-two-videos"]
    for argv in commands:
        run_command(argv)

    # poses: both videos in one reconstruction, in the public layout, close to the exact cameras
    data = tmp_path / "data" / "capture"
    manifest = json.loads((data / "prob3d_two_videos.json").read_text())
    poses = manifest["poses"]
    assert poses["tool"] == "pycolmap" and poses["frames"] == [36, 24]
    assert poses["registered"][0] >= 18 and poses["registered"][1] >= 12
    frames = json.loads((data / "transforms.json").read_text())["frames"]
    names = [Path(f["file_path"]).name for f in frames]
    assert any(re.fullmatch(r"frame_\d{5}\.png", n) for n in names)
    assert any(re.fullmatch(r"frame_1_\d{5}\.png", n) for n in names)
    from prob3d_plugins.protocol.pose_error import pose_errors

    truth = {
        Path(f["file_path"]).stem: np.array(f["transform_matrix"])
        for f in json.loads((tmp_path / "capture" / "truth" / "transforms.json").read_text())["frames"]
    }
    picked = {
        p["file"]: f"frame_{split}_{p['video_frame']:05d}"
        for key, split in (("0", "train"), ("1", "eval"))
        for p in manifest["videos"][key]["frames"]
    }
    estimated = np.array([f["transform_matrix"] for f in frames])
    exact = np.array([truth[picked[n]] for n in names])
    errors = pose_errors(estimated, exact)
    spread = np.linalg.norm(exact[:, None, :3, 3] - exact[None, :, :3, 3], axis=-1).max()
    assert np.median(errors["rotation_deg"]) < 3.0
    assert np.median(errors["position"]) < 0.03 * spread

    # pseudo-GT for the registered evaluation frames, then both evaluations scored against it
    pseudo = data / "pseudo_gt"
    eval_stems = [Path(n).stem for n in names if n.startswith("frame_1_")]
    assert sorted(p.stem for p in (pseudo / "depths").glob("*.npy")) == sorted(eval_stems)
    ns_eval = json.loads((tmp_path / "kplanes-small.json").read_text())
    protocol = json.loads((tmp_path / "kplanes-small-protocol.json").read_text())
    assert protocol["protocol"]["ground_truth"].startswith("pseudo")
    for key in ("psnr", "coverage", "depth_mse", "normals_mean"):
        assert np.isfinite(ns_eval["results"][key]), key
        assert ns_eval["results"][key] == pytest.approx(protocol["results"][key], rel=1e-4, abs=1e-6), key
    table = (tmp_path / "table.md").read_text().splitlines()
    assert table[2].startswith("| kplanes-small |") and table[3].startswith("| kplanes-small-via-eval-protocol |")
