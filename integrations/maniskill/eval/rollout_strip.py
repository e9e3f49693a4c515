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


def write_strip(path: str, rows: list[list[np.ndarray]], gap: int = 2, steps: list[int] | None = None,
                view_names: list[str] | None = None, title: str = "") -> None:
    """rows: per view a list of equally sized frames; one row per view. With `steps`, each frame
    is labelled with its step number; with `view_names`, each row with its view; a legend below
    says what the marks mean. Written atomically."""
    from PIL import Image, ImageDraw

    if not rows or not rows[0]:
        return
    fh, fw = rows[0][0].shape[:2]
    cols = max(len(r) for r in rows)
    label_w = 90 if view_names else 0
    head = (14 if title else 0) + (14 if steps else 0)
    legend = 30
    width = max(label_w + cols * (fw + gap) - gap, 420)
    height = head + len(rows) * (fh + gap) - gap + legend
    canvas = np.full((height, width, 3), 255, np.uint8)
    for r, frames in enumerate(rows):
        for c, f in enumerate(frames):
            y0, x0 = head + r * (fh + gap), label_w + c * (fw + gap)
            canvas[y0: y0 + fh, x0: x0 + fw] = f
    img = Image.fromarray(canvas)
    d = ImageDraw.Draw(img)
    black = (0, 0, 0)
    if title:
        d.text((2, 2), title, fill=black)
    if steps:
        for c, t in enumerate(steps[:cols]):
            d.text((label_w + c * (fw + gap) + 3, head - 13), f"step {t}", fill=black)
    if view_names:
        for r, name in enumerate(view_names[: len(rows)]):
            d.text((3, head + r * (fh + gap) + fh // 2 - 5), name, fill=black)
    # Legend: query point, then the track colour from now to the end of the horizon.
    y = height - legend + 6
    d.ellipse([4, y + 2, 10, y + 8], fill=(0, 255, 255))
    d.text((14, y), "query point", fill=black)
    x = 100
    for i in range(40):
        d.line([(x + i, y + 5), (x + i + 1, y + 5)], fill=_colour(i / 39), width=3)
    d.text((x + 46, y), "track: now (yellow) to +16 steps (magenta)", fill=black)
    tmp = f"{path}.tmp-{os.getpid()}.png"
    img.save(tmp)
    os.replace(tmp, path)
