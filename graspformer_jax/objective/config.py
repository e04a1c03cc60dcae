"""Typed settings of the training objective: loss weights and target assignment."""

from __future__ import annotations

import dataclasses

LEVEL_ASSIGNMENTS = ("size", "all")
CONF_LOSSES = ("bce", "focal")
CONF_TARGETS = ("binary", "iou", "iou_angle")
BOX_FRAMES = ("image", "grasp")


@dataclasses.dataclass(frozen=True)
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
        then ranks candidates by box quality) or "iou_angle" (that IoU times the angle head's
        probability of an angle within 30 deg). Negatives stay 0 (``objective/quality.py``).
      box_frame: "image" (CIoU on image-axis boxes, theta ignored: the paper's) or "grasp"
        (CIoU after rotating the centre offset into the assigned grasp's frame, so an offset
        along the jaws costs what it costs the rectangle metric).
      size_weight: weight of ``|log(w / w_gt)| + |log(h / h_gt)|`` on positive cells (the
        "size" term; 0 = off), a scale-free size error beside CIoU.
    """

    box_weight: float = 0.05
    angle_weight: float = 0.25
    class_weight: float = 0.5
    conf_weight: float = 1.0
    level_assignment: str = "size"
    pos_radius: float = 1.5
    ignore_radius: float = 0.0
    conf_loss: str = "bce"
    conf_normalizer: str = "cells"
    pos_conf_weight: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    angle_label_smoothing: float = 0.0
    clip_box_centre: bool = False
    box_centre_margin: float = 0.05
    conf_target: str = "binary"
    box_frame: str = "image"
    size_weight: float = 0.0

    def __post_init__(self):
        if self.level_assignment not in LEVEL_ASSIGNMENTS:
            raise ValueError(
                f"ObjectiveConfig.level_assignment: {self.level_assignment!r} is not one of "
                f"{LEVEL_ASSIGNMENTS}"
            )
        if self.conf_loss not in CONF_LOSSES:
            raise ValueError(
                f"ObjectiveConfig.conf_loss: {self.conf_loss!r} is not one of {CONF_LOSSES}"
            )
        if self.conf_normalizer not in ("cells", "positives"):
            raise ValueError(
                f"ObjectiveConfig.conf_normalizer: {self.conf_normalizer!r} is not 'cells' or "
                "'positives'"
            )
        if self.conf_target not in CONF_TARGETS:
            raise ValueError(
                f"ObjectiveConfig.conf_target: {self.conf_target!r} is not one of {CONF_TARGETS}"
            )
        if self.box_frame not in BOX_FRAMES:
            raise ValueError(
                f"ObjectiveConfig.box_frame: {self.box_frame!r} is not one of {BOX_FRAMES}"
            )
        if self.pos_radius <= 0:
            raise ValueError(f"ObjectiveConfig.pos_radius must be > 0, got {self.pos_radius}")
        for name in ("box_weight", "angle_weight", "class_weight", "conf_weight",
                     "size_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"ObjectiveConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.box_centre_margin < 0.5:
            raise ValueError(
                "ObjectiveConfig.box_centre_margin must be in [0, 0.5), got "
                f"{self.box_centre_margin}"
            )
        if not 0.0 <= self.angle_label_smoothing < 1.0:
            raise ValueError(
                "ObjectiveConfig.angle_label_smoothing must be in [0, 1), got "
                f"{self.angle_label_smoothing}"
            )
