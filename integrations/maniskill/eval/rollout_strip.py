"""Rollout strip: frames of one episode side by side, the predicted tracks drawn on them."""

from __future__ import annotations

import os

import numpy as np


def _colour(t: float) -> tuple[int, int, int]:
    """Track time 0..1 -> colour from yellow (now) to magenta (end of the horizon)."""
    return (255, int(255 * (1 - t)), int(255 * t))


def draw_tracks(frame: np.ndarray, tracks: np.ndarray | None, query_points: np.ndarray | None,
                scale: int = 2) -> np.ndarray:
    """frame: HxWx3 uint8; tracks: (P, T, 2) normalised (x/W, y/H); query_points: (P, 2).
    Returns the frame upscaled by `scale` with each track as a polyline, query points as dots."""
    from PIL import Image, ImageDraw

    h, w = frame.shape[:2]
    img = Image.fromarray(frame).resize((w * scale, h * scale), Image.NEAREST)
    if tracks is None:
        return np.asarray(img)
    d = ImageDraw.Draw(img)
    W, H = w * scale, h * scale
    for p in range(tracks.shape[0]):
        pts = [(float(x) * W, float(y) * H) for x, y in tracks[p]]
        for i in range(len(pts) - 1):
            d.line([pts[i], pts[i + 1]], fill=_colour(i / max(1, len(pts) - 2)), width=1)
        if query_points is not None:
            x, y = float(query_points[p, 0]) * W, float(query_points[p, 1]) * H
            d.ellipse([x - 1.5, y - 1.5, x + 1.5, y + 1.5], fill=(0, 255, 255))
    return np.asarray(img)


def write_strip(path: str, rows: list[list[np.ndarray]], gap: int = 2) -> None:
    """rows: per view a list of equally sized frames; one row per view. Written atomically."""
    from PIL import Image

    if not rows or not rows[0]:
        return
    fh, fw = rows[0][0].shape[:2]
    cols = max(len(r) for r in rows)
    canvas = np.full((len(rows) * (fh + gap) - gap, cols * (fw + gap) - gap, 3), 255, np.uint8)
    for r, frames in enumerate(rows):
        for c, f in enumerate(frames):
            canvas[r * (fh + gap): r * (fh + gap) + fh, c * (fw + gap): c * (fw + gap) + fw] = f
    tmp = f"{path}.tmp-{os.getpid()}.png"
    Image.fromarray(canvas).save(tmp)
    os.replace(tmp, path)
