"""prob3d's errors print as one line, in our CLIs and inside nerfstudio's own commands."""

from __future__ import annotations

import json
import os
import re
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
    ours = TwoVideoDataError("frame IMG_1.png: not a frame of either video")
    sys.excepthook(type(ours), ours, None)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: frame IMG_1.png: not a frame of either video")
    assert seen == []
    try:
        try:
            raise ours
        except TwoVideoDataError as inner:
            raise RuntimeError("wrapped by a caller") from inner
    except RuntimeError as outer:
        sys.excepthook(type(outer), outer, outer.__traceback__)
    assert seen == [RuntimeError] and capsys.readouterr().err == ""  # not itself ours: its full traceback
    boom = KeyError("other")
    sys.excepthook(KeyError, boom, None)
    assert seen == [RuntimeError, KeyError]  # not ours: the previous hook (full traceback) handles it
    monkeypatch.setenv(errors.TRACEBACK_ENV_VAR, "1")
    sys.excepthook(TwoVideoDataError, TwoVideoDataError("x"), None)
    assert seen == [RuntimeError, KeyError, TwoVideoDataError]


def _truncate(path: Path) -> Path:
    """Cut a JSON file in the middle, as an interrupted copy leaves it."""
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    return path


@pytest.mark.parametrize("case", ["frame-name", "truncated-transforms", "wrong-dataparser"])
def test_our_error_inside_real_ns_train_is_one_line(tmp_path: Path, case: str) -> None:
    data = tmp_path / "scene"
    shutil.copytree(DEMO, data)
    method, expected = "kplanes-small", "IMG_1"
    if case == "frame-name":
        meta = json.loads((data / "transforms.json").read_text())
        first = meta["frames"][0]["file_path"]
        (data / first).rename(data / "images" / "IMG_1.png")
        meta["frames"][0]["file_path"] = "images/IMG_1.png"  # not a frame of either video
        (data / "transforms.json").write_text(json.dumps(meta))
    elif case == "truncated-transforms":
        expected = f"{_truncate(data / 'transforms.json')}: not valid JSON"
    else:  # a triplane-latent run given two-video data instead of a collection
        method, expected = "triplane-latent-small", "needs the prob3d-collection dataparser"
    ns_train = Path(sys.executable).with_name("ns-train")
    env = dict(os.environ)
    env.pop(errors.TRACEBACK_ENV_VAR, None)
    cmd = [str(ns_train), method, "--data", str(data), "--output-dir", str(tmp_path / "out")]
    cmd += ["--vis", "tensorboard", "nerfbusters-data"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and expected in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr


def test_missing_clip_extra_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from prob3d_plugins.disentangle import clip_model

    monkeypatch.setitem(sys.modules, "open_clip", None)  # as if open_clip were not installed
    with pytest.raises(clip_model.ClipUnavailableError, match=r"pip install 'prob3d\[clip\]'") as err:
        clip_model.load_clip("tiny-random")
    assert isinstance(err.value, errors.Prob3dError) and "\n" not in str(err.value)


def _parser_with_truncated_file(kind: str, tmp_path: Path) -> tuple:
    """(parser config, the truncated file, the error class) of each parser that reads a JSON file."""
    from prob3d_plugins.disentangle.dataparser import MaskedSceneDataParserConfig
    from prob3d_plugins.kplanes.dataparsers import KPlanesBlenderDataParserConfig, KPlanesDNeRFDataParserConfig
    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
    from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig
    from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig, CollectionError

    data = tmp_path / "data"
    if kind in ("nerfbusters-data", "prob3d-scene", "prob3d-masked"):
        shutil.copytree(DEMO, data)
        bad = _truncate(data / "transforms.json")
        config = {
            "nerfbusters-data": NerfbustersDataParserConfig,
            "prob3d-scene": Prob3dSceneDataParserConfig,
            "prob3d-masked": MaskedSceneDataParserConfig,
        }[kind](data=data)
        return config, bad, TwoVideoDataError if kind == "nerfbusters-data" else errors.DataError
    if kind in ("kplanes-blender-data", "kplanes-dnerf-data"):
        data.mkdir()
        bad = data / "transforms_train.json"
        bad.write_text('{"camera_angle_x": 0.69, "frames": [{"file_path": "./train/r_0", "transfo')
        cls = KPlanesBlenderDataParserConfig if kind == "kplanes-blender-data" else KPlanesDNeRFDataParserConfig
        return cls(data=data), bad, errors.DataError
    (data / "instance_0").mkdir(parents=True)
    if kind == "prob3d-collection":
        bad = data / "collection.json"
        bad.write_text('{"instances": [{"path": "instance_0", "split": "tr')
    else:  # a truncated instance of a good collection
        (data / "collection.json").write_text(json.dumps({"instances": [{"path": "instance_0", "split": "train"}]}))
        bad = data / "instance_0" / "transforms_train.json"
        bad.write_text('{"camera_angle_x": 0.69, "frames": [')
    return CollectionDataParserConfig(data=data), bad, CollectionError


PARSERS = [
    "nerfbusters-data",
    "prob3d-scene",
    "prob3d-masked",
    "kplanes-blender-data",
    "kplanes-dnerf-data",
    "prob3d-collection",
    "prob3d-collection-instance",
]


@pytest.mark.parametrize("kind", PARSERS)
def test_a_truncated_json_file_fails_with_one_line_naming_it(kind: str, tmp_path: Path) -> None:
    config, bad, cls = _parser_with_truncated_file(kind, tmp_path)
    with pytest.raises(errors.Prob3dError) as err:
        config.setup().get_dataparser_outputs("train")
    message = str(err.value)
    assert type(err.value) is cls and isinstance(err.value, ValueError)
    assert message.startswith(f"{bad}: not valid JSON (") and "\n" not in message
    assert re.search(r" at line \d+, column \d+\); is the file complete\?$", message), message
    assert err.value.__cause__ is None and err.value.__suppress_context__  # no decoder traceback chained to it


def test_read_json_names_a_missing_or_binary_file(tmp_path: Path) -> None:
    from prob3d_plugins.common.files import read_json

    with pytest.raises(errors.DataError, match=r"missing\.json: not found$"):
        read_json(tmp_path / "missing.json")
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(TwoVideoDataError, match=r"binary\.json: cannot be read \("):
        read_json(tmp_path / "binary.json", TwoVideoDataError)
    (tmp_path / "good.json").write_text('{"frames": []}')
    assert read_json(tmp_path / "good.json") == {"frames": []}


def test_the_hook_prints_a_truncated_transforms_json_as_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """In-process half of the ns-train case: the parser's error, raised as nerfstudio's trainer would see it."""
    config, bad, _ = _parser_with_truncated_file("nerfbusters-data", tmp_path)
    previous: list = []
    monkeypatch.delenv(errors.TRACEBACK_ENV_VAR, raising=False)
    monkeypatch.setattr(sys, "excepthook", lambda *exc: previous.append(exc[0]))
    assert errors.install_one_line_errors()
    try:
        config.setup().get_dataparser_outputs("train")
    except Exception as raised:  # what reaches the top of ns-train
        sys.excepthook(type(raised), raised, raised.__traceback__)
    err = capsys.readouterr().err
    assert previous == [] and err.count("\n") == 1
    assert err.startswith(f"error: {bad}: not valid JSON (") and "Traceback" not in err
