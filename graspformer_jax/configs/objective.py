"""The objective's config: loss weights and target assignment (``objective/``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from graspformer_jax.configs.base import check_fields, ranged

#: The loss terms, in the order they are summed; each has a weight ``<term>_weight``.
LOSS_TERMS = ("box", "angle", "class", "conf", "size")
#: The range of every loss weight.
WEIGHT = "[0, 1000]"


@dataclass(frozen=True)
class ObjectiveConfig:
    """Loss weights and target-assignment parameters (see docs/objective.md).

    Weights: total = box_weight * CIoU + angle_weight * CE(angle) + class_weight * CE(category)
    + conf_weight * confidence. ``box_weight``, ``angle_weight``, ``class_weight`` are the paper's
    omega, beta, lambda; ``conf_weight`` (gamma) is ours: 1.0, the objectness gain of the YOLOv5
    recipe the paper's three weights come from.

    Assignment:
      level_assignment: "size" puts a grasp on the one level whose anchor
        (``anchor_scale * stride``) is nearest to ``sqrt(w * h)`` in log scale; "all" on every
        level.
      pos_radius: the cell holding a grasp centre is always positive; so is every cell whose centre
        lies within this Chebyshev distance (in cells) of an assigned grasp centre
        (0.5 = only the cell holding the centre, 1.5 = its 3x3 neighbourhood).
      ignore_radius: cells that are not positive but lie within this Chebyshev distance (cells)
        are left out of the confidence loss (neither positive nor negative); <= pos_radius: off.
      conf_loss: "bce" (binary cross-entropy) or "focal" (sigmoid focal loss).
      conf_normalizer: "cells" divides the summed confidence loss by the number of counted cells
        (mean BCE), "positives" by the number of positive cells (the RetinaNet convention).
      pos_conf_weight: weight of a positive cell's confidence term relative to a negative one.
      focal_alpha, focal_gamma: focal-loss parameters (used with conf_loss="focal").
      angle_label_smoothing: label smoothing of the angle cross-entropy (0 = off).
      clip_box_centre: move the box target's centre to the nearest point of the cell, inset by
        ``box_centre_margin`` cells, so a neighbouring positive cell regresses a centre its
        ``sigmoid`` offsets can reach; its w and h stay the grasp's. Off: the raw grasp centre,
        whose unreachable offset makes CIoU favour too-large boxes on neighbouring cells.
      conf_target: the confidence target of a positive cell: "binary" (1), "iou" (the
        grasp-frame IoU of its decoded box with its assigned grasp, stop-gradient: the score
        then ranks candidates by box quality), "iou_angle" (that IoU times the angle head's
        probability of an angle within 30 deg) or "iou_any" (the largest grasp-frame IoU over
        every labelled grasp of the image within 30 deg of the cell's predicted angle: what
        the rectangle metric asks). Negatives stay 0 (``objective/quality.py``).
      box_frame: "image" (CIoU on image-axis boxes, theta ignored: the paper's) or "grasp"
        (CIoU after rotating the centre offset into the assigned grasp's frame, so an offset
        along the jaws costs what it costs the rectangle metric).
      size_weight: weight of ``|log(w / w_gt)| + |log(h / h_gt)|`` on positive cells (the
        "size" term; 0 = off), a scale-free size error beside CIoU.
      hard_negative_weight: weight of a hard-negative cell's confidence term (a counted
        negative cell claimed by a Cornell ``cneg`` rectangle, ``objective/targets.py``)
        relative to other negative cells; 1.0 = off (the negatives are then not read).
    """

    box_weight: float = ranged(0.05, WEIGHT)
    angle_weight: float = ranged(0.25, WEIGHT)
    class_weight: float = ranged(0.5, WEIGHT)
    conf_weight: float = ranged(1.0, WEIGHT)
    level_assignment: Literal["size", "all"] = "size"
    pos_radius: float = ranged(1.5, "(0, 10]")
    ignore_radius: float = ranged(0.0, "[0, 10]")
    conf_loss: Literal["bce", "focal"] = "bce"
    conf_normalizer: Literal["cells", "positives"] = "cells"
    pos_conf_weight: float = ranged(1.0, WEIGHT)
    focal_alpha: float = ranged(0.25, "[0, 1]")
    focal_gamma: float = ranged(2.0, "[0, 10]")
    angle_label_smoothing: float = ranged(0.0, "[0, 1)")
    clip_box_centre: bool = False
    box_centre_margin: float = ranged(0.05, "[0, 0.5)")
    conf_target: Literal["binary", "iou", "iou_angle", "iou_any"] = "binary"
    box_frame: Literal["image", "grasp"] = "image"
    size_weight: float = ranged(0.0, WEIGHT)
    hard_negative_weight: float = ranged(1.0, WEIGHT)

    def __post_init__(self):
        check_fields(self)

    @property
    def uses_negatives(self) -> bool:
        """True when the loss reads the data's negative rectangles (hard negatives)."""
        return self.hard_negative_weight != 1.0

    def weight(self, term: str) -> float:
        """The weight of a loss term (one of ``LOSS_TERMS``)."""
        return getattr(self, f"{term}_weight")
