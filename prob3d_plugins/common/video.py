"""Browser-playable video: every ``.mp4`` the project writes is H.264 in ``yuv420p`` with even dimensions.

Browsers play H.264 only in 4:2:0 chroma, and 4:2:0 needs an even width and height; OpenCV's default ``mp4v``
(MPEG-4 part 2) plays in no browser. Frames are encoded with PyAV's bundled ffmpeg (``av``, a dependency).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence, Union

import numpy as np

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.common.files import atomic_file

__all__ = ["H264_ENCODERS", "VideoError", "even_frame", "h264_encoder", "write_h264"]

H264_ENCODERS = ("libx264", "h264", "libopenh264")
"""PyAV encoders that write H.264, in order of preference."""


class VideoError(Prob3dError, ValueError):
    """A video that cannot be written (no frames, bad frames, no H.264 encoder); one-line message."""


def h264_encoder() -> str:
    """The first H.264 encoder PyAV offers (see :data:`H264_ENCODERS`)."""
    import av

    for name in H264_ENCODERS:
        if name in av.codecs_available:
            try:
                av.codec.Codec(name, "w")
            except Exception:  # listed but not an encoder in this build
                continue
            return name
    raise VideoError(
        "PyAV has no H.264 encoder in this build (install the `av` wheel from PyPI, which bundles libx264)"
    )


def even_frame(image: np.ndarray) -> np.ndarray:
    """A uint8 ``[H, W, 3]`` frame padded (by repeating its last row / column) to an even height and width."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise VideoError(f"a video frame must be a uint8 [H, W, 3] RGB image, got {image.dtype} {tuple(image.shape)}")
    pad = ((0, image.shape[0] % 2), (0, image.shape[1] % 2), (0, 0))
    return np.pad(image, pad, mode="edge") if any(p[1] for p in pad) else image


def write_h264(
    path: Union[str, Path], frames: Union[Sequence[np.ndarray], Iterable[np.ndarray]], fps: float, crf: int = 18
) -> Path:
    """Write uint8 RGB frames as a browser-playable H.264 ``.mp4`` (``yuv420p``, even dimensions, the index at the
    front so that playback starts while it loads), atomically.

    Args:
        path: the ``.mp4`` to write (its folder is created; written to a temporary file and renamed into place).
        frames: ``[H, W, 3]`` uint8 RGB frames, all of one size (odd sizes are padded by one row / column).
        fps: frames per second (a positive number; fractional rates are kept as a fraction).
        crf: x264's constant rate factor (lower: better quality, larger file; 18 is visually lossless).
    """
    import fractions

    import av

    if not fps or fps <= 0:
        raise VideoError(f"frames per second must be positive, got {fps}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    codec = h264_encoder()
    count, size = 0, None
    with atomic_file(path, suffix=path.suffix or ".mp4") as tmp:
        with av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"}) as container:
            stream = None
            for frame in frames:
                frame = even_frame(frame)
                if stream is None:
                    size = frame.shape[:2]
                    rate = fractions.Fraction(fps).limit_denominator(1001)
                    stream = container.add_stream(codec, rate=rate)
                    stream.height, stream.width = size
                    stream.pix_fmt = "yuv420p"
                    if codec == "libx264":
                        # mbtree=0: with x264's macroblock-tree rate control the bitstream, and so the decoded
                        # pixels the real-capture path reads, differed from run to run on identical frames (measured
                        # on the 96 px two-video scene: 5 encodes, 4 different results; with mbtree=0, 5 identical)
                        stream.options = {"crf": str(int(crf)), "preset": "medium", "x264-params": "mbtree=0"}
                elif frame.shape[:2] != size:
                    raise VideoError(f"video frame {count} is {frame.shape[:2]}, the first frame {size}")
                for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                    container.mux(packet)
                count += 1
            if stream is None:
                raise VideoError(f"{path}: no frames to write")
            for packet in stream.encode():
                container.mux(packet)
    return path
