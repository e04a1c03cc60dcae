"""Test-time augmentation: run the model on transformed copies of each input, map every view's
candidates back to the input's pixels and fuse them.

Spec strings (``experiments.eval --tta``, ``inference.load(tta=...)``, ``experiments.cv
--variant tta:...``): a comma list of view groups whose product is run, then optional ``+``
options::

    flip          identity and the horizontal flip (2 views)
    vflip         identity and the vertical flip (2 views)
    rot90         rotations by 0, 90, 180, 270 deg (4 views; exact pixel permutations)
    rotN          N rotations by 360/N deg about the centre (bilinear, black corners)
    +max          fusion: a candidate keeps its own score (plain pooling, then NMS)
    +mean         each kept grasp's geometry becomes the score-weighted mean of its matches

e.g. ``flip,rot90`` (8 views, vote fusion) or ``flip+mean``. Default fusion ``vote``: the fused
score of a candidate is the mean over views of the best score among that view's candidates
overlapping it with IoU > ``match_iou`` (0 when none): a grasp found by every view ranks above
one that a single view is sure of. Then the usual threshold and rotated NMS. Views are exact for
flips and 90 deg rotations; ``rotN`` loses the corners of the square input. The heatmap returned
is the identity view's. Reported separately from single-pass accuracy.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re

import cv2
import numpy as np

from graspformer_jax import geometry
from graspformer_jax.evaluation import decode

FUSIONS = ("vote", "max")
SPEC_HELP = ("test-time augmentation: view groups flip, vflip, rot90, rotN (comma: their "
             "product) and options +max, +mean; 'none': single pass")


@dataclasses.dataclass(frozen=True)
class TTASpec:
    """Parsed spec: ``views`` (tuples of (flip_x, flip_y, degrees)), fusion, box averaging."""

    text: str
    views: tuple[tuple[bool, bool, float], ...]
    fusion: str = "vote"
    mean_boxes: bool = False


def _group(name: str) -> list[tuple[bool, bool, float]]:
    if name == "flip":
        return [(False, False, 0.0), (True, False, 0.0)]
    if name == "vflip":
        return [(False, False, 0.0), (False, True, 0.0)]
    if name == "rot90":
        return [(False, False, 90.0 * k) for k in range(4)]
    m = re.fullmatch(r"rot(\d+)", name)
    if m and int(m.group(1)) >= 1:
        n = int(m.group(1))
        return [(False, False, 360.0 * k / n) for k in range(n)]
    raise ValueError(f"TTA spec: unknown view group {name!r} (use flip, vflip, rot90, rotN)")


def parse_spec(text: str) -> TTASpec:
    """``"flip,rot90+mean"`` -> TTASpec (ValueError naming the bad part)."""
    head, *options = [p.strip() for p in str(text).split("+")]
    groups = [g.strip() for g in head.split(",") if g.strip()]
    if not groups:
        raise ValueError(f"TTA spec {text!r}: no view group (e.g. flip, rot90, flip,rot90)")
    views: list[tuple[bool, bool, float]] = [(False, False, 0.0)]
    for name in groups:
        group = _group(name)
        views = [(a[0] ^ b[0], a[1] ^ b[1], (a[2] + b[2]) % 360.0)
                 for a, b in itertools.product(views, group)]
    unique = tuple(dict.fromkeys(views))
    fusion, mean_boxes = "vote", False
    for opt in options:
        if opt in FUSIONS:
            fusion = opt
        elif opt == "mean":
            mean_boxes = True
        else:
            raise ValueError(f"TTA spec {text!r}: unknown option +{opt} (use +max, +mean)")
    return TTASpec(str(text), unique, fusion, mean_boxes)


def view_matrix(view: tuple[bool, bool, float], size: int) -> np.ndarray:
    """2x3 map from input pixels to the view's pixels (flips first, then a rotation by
    ``degrees`` counter-clockwise on screen, about the image centre)."""
    flip_x, flip_y, degrees = view
    c = (size - 1) / 2.0
    a = math.radians(degrees)
    cos, sin = round(math.cos(a), 12), round(math.sin(a), 12)
    rot = np.array([[cos, sin], [-sin, cos]])  # rows grow downwards (as iterator.augment_matrix)
    linear = rot @ np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0])
    offset = np.array([c, c]) - linear @ np.array([c, c])
    return np.concatenate([linear, offset[:, None]], axis=1)


def apply_view(images: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(B, S, S, 3) uint8 -> the same images warped by ``matrix`` (black outside)."""
    s = images.shape[1]
    if np.allclose(matrix, [[1, 0, 0], [0, 1, 0]]):
        return images
    return np.stack([cv2.warpAffine(im, matrix, (s, s), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                     for im in images])


def fuse(grasps: list[np.ndarray], scores: list[np.ndarray], classes: list[np.ndarray], *,
         fusion: str = "vote", match_iou: float = 0.5,
         mean_boxes: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's per-view candidates (already in input pixels) -> pooled (P, 5) grasps,
    (P,) fused scores and (P,) classes (see the module docstring)."""
    g = np.concatenate(grasps).reshape(-1, 5)
    s = np.concatenate(scores).astype(np.float64)
    c = np.concatenate(classes)
    view_of = np.concatenate([np.full(len(x), v) for v, x in enumerate(scores)])
    if fusion == "max" and not mean_boxes:
        return g, s, c
    ious = geometry.iou_matrix(g, g)
    match = (ious > match_iou) & (c[:, None] == c[None, :])
    np.fill_diagonal(match, True)
    n_views = len(scores)
    best = np.zeros((len(s), n_views))
    best_j = np.full((len(s), n_views), -1)
    for v in range(n_views):
        cols = np.nonzero(view_of == v)[0]
        if len(cols) == 0:
            continue
        cand = np.where(match[:, cols], s[cols][None, :], -1.0)
        k = np.argmax(cand, axis=1)
        has = cand[np.arange(len(s)), k] >= 0
        best[:, v] = np.where(has, cand[np.arange(len(s)), k], 0.0)
        best_j[:, v] = np.where(has, cols[k], -1)
    fused = best.mean(axis=1) if fusion == "vote" else s
    if mean_boxes:
        g = np.stack([_mean_of_matches(g, best_j[i], best[i], i) for i in range(len(s))])
    return g, fused, c


def _mean_of_matches(g: np.ndarray, members: np.ndarray, weights: np.ndarray,
                     own: int) -> np.ndarray:
    """The score-weighted mean of candidate ``own``'s per-view matches ``members`` (-1: none
    in that view); its own geometry when their scores are all 0."""
    found = members >= 0
    if weights[found].sum() <= 0:
        return g[own]
    return geometry.weighted_mean_grasp(g[members[found]], weights[found])


class TTAPredictor:
    """Wraps a ``Predictor`` (live model or bundle) and is used as one: same ``detect_batch``
    / ``predict_arrays`` / ``predict`` interface, each batch run once per view (the base's
    ``run_batch``). ``per_view`` candidates per view are fused.
    ``run_batch`` is the base's single view, not what this predicts (``device_candidates``
    False: evaluation must call ``detect_batch``)."""

    device_candidates = False

    def __init__(self, base, spec: str | TTASpec, *, per_view: int = 20, match_iou: float = 0.5):
        self.base = base
        self.spec = spec if isinstance(spec, TTASpec) else parse_spec(spec)
        self.per_view, self.match_iou = int(per_view), float(match_iou)
        self.image_size, self.n_classes = base.image_size, base.n_classes
        self.class_names, self.settings = base.class_names, base.settings
        # what the base holds and was trained on (eval and predict print and record them)
        self.origin = dict(getattr(base, "origin", None) or {})
        self.train_data = dict(getattr(base, "train_data", None) or {})
        self.tta, self.runtime = self.spec.text, getattr(base, "runtime", "jax")
        self.description = f"{base.description} with TTA {self.spec.text} " \
                           f"({len(self.spec.views)} views)"

    def detect_batch(self, images: np.ndarray, settings=None):
        """(B, S, S, 3) inputs -> (list of (K, 7) fused rows in input pixels, identity
        heatmaps)."""
        st = settings or self.settings
        s = self.image_size
        per_image = [([], [], []) for _ in range(len(images))]
        heatmaps = None
        for view in self.spec.views:
            m = view_matrix(view, s)
            out = self.base.run_batch(apply_view(np.asarray(images), m))
            if heatmaps is None:
                heatmaps = out["heatmap"]  # the first view is the identity
            back = cv2.invertAffineTransform(m)
            k = min(self.per_view, out["scores"].shape[1])
            for i, (gs, ss, cs) in enumerate(per_image):
                gs.append(geometry.transform_grasps(out["grasps"][i, :k], back))
                ss.append(out["scores"][i, :k])
                cs.append(out["classes"][i, :k])
        rows = []
        for gs, ss, cs in per_image:
            g, f, c = fuse(gs, ss, cs, fusion=self.spec.fusion, match_iou=self.match_iou,
                           mean_boxes=self.spec.mean_boxes)
            rows.append(decode.select_grasps(g, c, f, score_threshold=st.score_threshold,
                                             nms_iou=st.nms_iou, max_grasps=st.max_grasps,
                                             class_aware=st.class_aware,
                                             max_per_class=st.max_per_class,
                                             rank_decay=st.rank_decay,
                                             vote_iou=st.vote_iou))
        return rows, heatmaps

    def run_batch(self, images: np.ndarray):
        return self.base.run_batch(images)

    def predict_arrays(self, images_rgb, crop=None, settings=None):
        """As ``Predictor.predict_arrays``: the base prepares each source image and maps the
        grasps back; the detection in between is this wrapper's (every view, fused)."""
        return self.base.predict_arrays(images_rgb, crop, settings, detect=self.detect_batch)

    def prepare(self, image_rgb, crop=None):
        return self.base.prepare(image_rgb, crop)

    def predict(self, image_rgb, crop=None) -> list[dict]:
        return self.predict_arrays([image_rgb], crop)[0].records(self.class_names)


def canonical_spec(spec: str | None) -> str | None:
    """The spec's text after checking it (ValueError naming the bad part), or None for a
    single pass (None, ``""`` or ``"none"``)."""
    return None if not spec or spec == "none" else parse_spec(spec).text


def with_tta(predictor, spec: str | None, **kwargs):
    """``predictor`` itself for a single-pass spec (:func:`canonical_spec`), else a
    :class:`TTAPredictor`."""
    return predictor if canonical_spec(spec) is None else TTAPredictor(predictor, spec, **kwargs)
