"""Headless H.264 video writing and frame annotation (pick -> place arrows, captions)."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np


def write_mp4(path: str | Path, frames, fps: int = 20) -> Path:
    """Write uint8 RGB frames (T, H, W, 3) as a browser-playable H.264 mp4 (yuv420p)."""
    import imageio_ffmpeg

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty uint8 array (T, H, W, 3), got {frames.dtype} {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = imageio_ffmpeg.write_frames(
        str(path), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=2,
        output_params=["-crf", "23", "-movflags", "+faststart"],
    )
    with warnings.catch_warnings():  # ffmpeg is fork-exec'd at once: JAX's fork warning does not apply
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        writer.send(None)
    for f in frames:
        writer.send(np.ascontiguousarray(f))
    writer.close()
    return path


def read_mp4(path: str | Path) -> np.ndarray:
    """Decode an mp4 into uint8 RGB frames (T, H, W, 3) (used by tests)."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    with warnings.catch_warnings():  # as in write_mp4: ffmpeg is exec'd right after the fork
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        meta = reader.__next__()
    w, h = meta["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])


def uv_to_px(uv, size: int) -> tuple[int, int]:
    """Normalised image coordinates -> integer pixel (x, y) of a ``size`` image."""
    u, v = float(uv[0]), float(uv[1])
    return int(round((u + 1) * size / 2 - 0.5)), int(round((v + 1) * size / 2 - 0.5))


def draw_action(frame: np.ndarray, action, color=(255, 230, 0)) -> np.ndarray:
    """Draw a pick -> place arrow of an action (pick u, pick v, place u, place v) onto a copy of ``frame``."""
    out = np.ascontiguousarray(frame.copy())
    size = out.shape[0]
    p0, p1 = uv_to_px(action[:2], size), uv_to_px(action[2:], size)
    thick = max(1, size // 160)
    cv2.circle(out, p0, 2 * thick + 1, color, -1, lineType=cv2.LINE_AA)
    cv2.arrowedLine(out, p0, p1, color, thick, line_type=cv2.LINE_AA, tipLength=0.15)
    return out


def caption(frame: np.ndarray, text: str) -> np.ndarray:
    """Frame with a dark caption bar and ``text`` at the bottom."""
    out = np.ascontiguousarray(frame.copy())
    h, w = out.shape[:2]
    bar = max(14, h // 14)
    out[h - bar :] = (0.35 * out[h - bar :]).astype(np.uint8)
    scale = bar / 30.0
    width = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
    scale *= min(1.0, (w - 8) / max(width, 1))  # shrink a long caption to fit the frame
    cv2.putText(out, text, (4, h - bar // 4 - 1), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                max(1, int(round(scale * 1.5))), cv2.LINE_AA)
    return out
