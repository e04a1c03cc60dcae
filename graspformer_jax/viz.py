"""Pictures: grasp rectangles on images, the graspable-score heatmap, loss curves (the detection
figure of predict and eval, built from these, is ``evaluation.pictures``).

Images are (H, W, 3) uint8 **RGB** (as everywhere in the package); PNGs are written atomically.
A grasp rectangle is drawn with its two jaw edges (the plates, edges 1->2 and 3->0 of
``geometry.grasps_to_rectangles``) thick in the jaw colour and the two opening edges thin in the
rectangle's own colour, plus a label ``theta`` (degrees) and the score.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np

from graspformer_jax.fileio import atomic_write_bytes
from graspformer_jax.geometry import grasps_to_rectangles

PRED_COLOUR = (40, 120, 255)   # RGB: opening edges of predictions
JAW_COLOUR = (255, 40, 40)     # RGB: jaw plates of predictions
GT_COLOUR = (40, 200, 40)      # RGB: ground truth (all edges)


def save_png(path, image_rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB image as PNG, atomically. Returns the path."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.asarray(image_rgb, np.uint8),
                                                cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed for an image of shape {image_rgb.shape}")
    atomic_write_bytes(path, buf.tobytes())
    return Path(path)


def _scale_for(image: np.ndarray) -> float:
    return max(image.shape[:2]) / 480.0


def draw_grasps(image: np.ndarray, grasps, *, colour=PRED_COLOUR, jaw_colour=JAW_COLOUR,
                labels: bool = True, thickness: int | None = None) -> np.ndarray:
    """A copy of ``image`` with (K, 5|7) grasps drawn (theta in radians; column 6 = score).

    Jaw edges are drawn thicker in ``jaw_colour``; ``labels`` adds ``"<theta>deg <score>"``.
    """
    out = np.ascontiguousarray(np.array(image, np.uint8, copy=True))
    rows = np.asarray(grasps, np.float64).reshape(-1, np.shape(grasps)[-1] if np.size(grasps)
                                                  else 5)
    if len(rows) == 0:
        return out
    s = _scale_for(out)
    t = thickness or max(1, int(round(1.5 * s)))
    rects = grasps_to_rectangles(rows[:, :5])
    pts = np.round(rects).astype(np.int32)
    for r, p in zip(rows, pts, strict=True):
        cv2.line(out, tuple(map(int, p[0])), tuple(map(int, p[1])), colour, t, cv2.LINE_AA)
        cv2.line(out, tuple(map(int, p[2])), tuple(map(int, p[3])), colour, t, cv2.LINE_AA)
        cv2.line(out, tuple(map(int, p[1])), tuple(map(int, p[2])), jaw_colour, 2 * t, cv2.LINE_AA)
        cv2.line(out, tuple(map(int, p[3])), tuple(map(int, p[0])), jaw_colour, 2 * t, cv2.LINE_AA)
        if labels:
            text = f"{np.degrees(r[4]):.0f}deg"
            if len(r) >= 7:
                text += f" {r[6]:.2f}"
            org = (int(r[0]) + 3, int(r[1]) - 3)
            font = 0.35 * max(s, 0.6)
            cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 3 * t,
                        cv2.LINE_AA)
            cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, (255, 255, 255), t,
                        cv2.LINE_AA)
    return out


def draw_ground_truth(image: np.ndarray, grasps) -> np.ndarray:
    """Ground-truth rectangles, thin and all in ``GT_COLOUR``, no labels."""
    return draw_grasps(image, grasps, colour=GT_COLOUR, jaw_colour=GT_COLOUR, labels=False,
                       thickness=1)


def heatmap_overlay(image: np.ndarray, heatmap, alpha: float = 0.5) -> np.ndarray:
    """``heatmap`` (h, w) scores in [0, 1] resized over the (H, W, 3) image with the JET colour
    map (blue 0 -> red 1), blended with weight ``alpha``."""
    hm = np.clip(np.nan_to_num(np.asarray(heatmap, np.float32)), 0.0, 1.0)
    if hm.ndim != 2:
        raise ValueError(f"heatmap must be (h, w), got shape {hm.shape}")
    h, w = image.shape[:2]
    hm = cv2.resize(hm, (w, h), interpolation=cv2.INTER_LINEAR)
    colour = cv2.cvtColor(cv2.applyColorMap(np.uint8(np.round(hm * 255)), cv2.COLORMAP_JET),
                          cv2.COLOR_BGR2RGB)
    blend = (1 - alpha) * np.asarray(image, np.float32) + alpha * colour.astype(np.float32)
    return np.clip(np.round(blend), 0, 255).astype(np.uint8)


def heatmap_in_source(heatmap, crop_box, height: int, width: int) -> np.ndarray:
    """A (h, w) heatmap of the ``(x0, y0, side)`` crop placed into an (height, width) map of
    the source image (zeros outside the crop)."""
    x0, y0, side = (int(v) for v in crop_box)
    hm = cv2.resize(np.asarray(heatmap, np.float32), (side, side), interpolation=cv2.INTER_LINEAR)
    full = np.zeros((height, width), np.float32)
    xs, ys = max(0, x0), max(0, y0)
    xe, ye = min(width, x0 + side), min(height, y0 + side)
    if xe > xs and ye > ys:
        full[ys:ye, xs:xe] = hm[ys - y0: ye - y0, xs - x0: xe - x0]
    return full


def save_figure(fig, path, *, dpi: int = 80) -> Path:
    """Save a matplotlib figure as PNG, atomically, and close it. Returns the path."""
    import matplotlib.pyplot as plt  # here, not at the top: slow, and it picks a backend

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def plot_curves(history: dict, path, *, title: str = "") -> Path:
    """Line plots of ``history = {name: [(step, value), ...]}``, one panel per name, saved as
    a PNG (matplotlib Agg, atomic). Returns the path."""
    import matplotlib  # here, not at the top: pyplot is slow and picks a backend

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    names = [k for k, v in history.items() if len(v)]
    if not names:
        raise ValueError("plot_curves: the history holds no points")
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        pts = np.asarray(history[name], np.float64).reshape(-1, 2)
        ax.plot(pts[:, 0], pts[:, 1], marker="." if len(pts) < 30 else None)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
