"""prob3d's errors print as one line, in our CLIs and inside nerfstudio's own commands."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from prob3d_plugins.common import errors
from prob3d_plugins.common.errors import TwoVideoDataError
from prob3d_plugins.disentangle.dataparser import MaskError
from prob3d_plugins.nerfbusters.cube_prior import CheckpointError

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


@pytest.mark.parametrize("cls", [TwoVideoDataError, MaskError, CheckpointError])
def test_project_errors_share_one_base_and_keep_their_builtin_base(cls: type) -> None:
    assert issubclass(cls, errors.Prob3dError) and issubclass(cls, ValueError)


def test_hook_prints_one_line_for_prob3d_errors_and_defers_the_rest(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    seen: list = []
    monkeypatch.delenv(errors.TRACEBACK_ENV_VAR, raising=False)
    monkeypatch.setattr(sys, "excepthook", lambda *exc: seen.append(exc[0]))
    assert errors.install_one_line_errors() and errors.install_one_line_errors()  # idempotent
    try:
        try:
            raise TwoVideoDataError("frame IMG_1.png: not a frame of either video")
        except TwoVideoDataError as inner:
            raise RuntimeError("wrapped by a caller") from inner
    except RuntimeError as outer:
        sys.excepthook(type(outer), outer, outer.__traceback__)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: frame IMG_1.png: not a frame of either video")
    assert seen == []
    boom = KeyError("other")
    sys.excepthook(KeyError, boom, None)
    assert seen == [KeyError]  # not ours: the previous hook (full traceback) handles it
    monkeypatch.setenv(errors.TRACEBACK_ENV_VAR, "1")
    sys.excepthook(TwoVideoDataError, TwoVideoDataError("x"), None)
    assert seen == [KeyError, TwoVideoDataError]


def test_our_error_inside_real_ns_train_is_one_line(tmp_path: Path) -> None:
    data = tmp_path / "scene"
    shutil.copytree(DEMO, data)
    meta = json.loads((data / "transforms.json").read_text())
    first = meta["frames"][0]["file_path"]
    (data / first).rename(data / "images" / "IMG_1.png")
    meta["frames"][0]["file_path"] = "images/IMG_1.png"  # not a frame of either video
    (data / "transforms.json").write_text(json.dumps(meta))
    ns_train = Path(sys.executable).with_name("ns-train")
    env = dict(os.environ)
    env.pop(errors.TRACEBACK_ENV_VAR, None)
    cmd = [str(ns_train), "kplanes-small", "--data", str(data), "--output-dir", str(tmp_path / "out")]
    cmd += ["--vis", "tensorboard", "nerfbusters-data"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "IMG_1" in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr


def test_missing_clip_extra_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from prob3d_plugins.disentangle import clip_model

    monkeypatch.setitem(sys.modules, "open_clip", None)  # as if open_clip were not installed
    with pytest.raises(clip_model.ClipUnavailableError, match=r"pip install 'prob3d\[clip\]'") as err:
        clip_model.load_clip("tiny-random")
    assert isinstance(err.value, errors.Prob3dError) and "\n" not in str(err.value)
