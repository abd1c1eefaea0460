"""prob3d-process-two-videos: frame extraction (PyAV's bundled ffmpeg), naming and splitting on small videos written
by opencv."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from prob3d_plugins.protocol.dataparser import video_index
from prob3d_plugins.protocol.process_videos import count_frames, extract_frames
from prob3d_plugins.scripts.process_two_videos import main as process


def _write_video(path: Path, frames: int, blurred: tuple[int, ...] = (), size=(48, 32)) -> Path:
    """An MJPG video whose frame k shows the number k as a stripe pattern; ``blurred`` frames are Gaussian-blurred."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    assert writer.isOpened()
    rng = np.random.default_rng(0)
    for k in range(frames):
        img = (rng.random((size[1], size[0], 3)) * 255).astype(np.uint8)
        img[:2, :, :] = k * 8  # brightness of the top rows encodes the frame number
        if k in blurred:
            img[2:] = cv2.GaussianBlur(img[2:], (9, 9), 4)
        writer.write(img)
    writer.release()
    return path


def test_extract_picks_evenly_and_blur_aware_avoids_blurred_frames(tmp_path):
    video = _write_video(tmp_path / "v.avi", 20, blurred=(1, 2, 6, 7, 11, 12, 16, 17))
    assert count_frames(video) == 20
    out = tmp_path / "plain"
    out.mkdir()
    picks = extract_frames(video, out, "frame_", 4, selection="uniform")
    assert [p["file"] for p in picks] == [f"frame_{k:05d}.png" for k in range(1, 5)]
    assert [p["video_frame"] for p in picks] == [2, 7, 12, 17]  # middles of [0,5) [5,10) [10,15) [15,20)
    sharp = tmp_path / "sharp"
    sharp.mkdir()
    picks = extract_frames(video, sharp, "frame_", 4, selection="sharpest")
    assert all(p["video_frame"] not in (1, 2, 6, 7, 11, 12, 16, 17) for p in picks)
    assert all(5 * k <= p["video_frame"] < 5 * (k + 1) for k, p in enumerate(picks))
    # a target above the frame count gives every frame once
    every = tmp_path / "every"
    every.mkdir()
    assert len(extract_frames(video, every, "frame_", 50)) == 20


def test_cli_names_frames_per_layout_and_refuses_to_overwrite(tmp_path, capsys):
    train = _write_video(tmp_path / "train.avi", 12)
    evalv = _write_video(tmp_path / "eval.avi", 9)
    out = tmp_path / "scene"
    argv = [str(train), str(evalv), "--output-dir", str(out), "--num-frames-target", "6", "--poses", "none"]
    assert process(argv) == 0
    names = sorted(p.name for p in (out / "images").iterdir())
    assert names[:3] == ["frame_00001.png", "frame_00002.png", "frame_00003.png"]
    videos = [video_index(n) for n in names]
    assert videos.count(0) == 6 and videos.count(1) == 3  # eval target defaults to half
    manifest = json.loads((out / "prob3d_two_videos.json").read_text())
    assert manifest["poses"] is None and manifest["videos"]["1"]["prefix"] == "frame_1_"
    first = (out / "images" / "frame_00001.png").read_bytes()
    assert process(argv) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "images" / "frame_00001.png").read_bytes() == first
    assert process([*argv, "--overwrite", "--num-frames-target", "4"]) == 0
    assert len(list((out / "images").iterdir())) == 4 + 2


def test_unreadable_video_gives_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "broken.mp4"
    bad.write_text("not a video")
    good = _write_video(tmp_path / "good.avi", 4)
    assert process([str(bad), str(good), "--output-dir", str(tmp_path / "o"), "--poses", "none"]) == 2
    err = capsys.readouterr().err
    assert "broken.mp4: ffmpeg cannot read this file as a video" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
    assert process([str(tmp_path / "nope.mp4"), str(good), "--output-dir", str(tmp_path / "o")]) == 2
    assert "nope.mp4: not found" in capsys.readouterr().err
    with pytest.raises(ValueError, match="at least 1"):
        extract_frames(good, tmp_path, "frame_", 0)


def test_colmap_binary_option_fails_clearly_when_colmap_is_not_on_path(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # nothing on PATH
    good = _write_video(tmp_path / "good.avi", 4)
    out = tmp_path / "o"
    assert process([str(good), str(good), "--output-dir", str(out), "--poses", "colmap"]) == 2
    err = capsys.readouterr().err
    assert "colmap: not on PATH (use the default --poses pycolmap" in err and err.count("\n") == 1
    assert not out.exists() and not list(tmp_path.glob(".o_*"))
