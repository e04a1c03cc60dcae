"""Online augmentation of one sample (applied by the iterator, deterministic per sample).

A random geometric transform about the image centre (flip, scale, rotation, shift) moves the
image and its grasps together; grasps whose centre leaves the image are dropped, and when none
would be left the geometric part is skipped for that sample. A random colour transform
(brightness, contrast, saturation) follows. The random draws come from the generator the
iterator seeds with ``(seed, epoch, sample index)``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from graspformer_jax import geometry
from graspformer_jax.configs.data import Augment
from graspformer_jax.data import transforms

_LUMA = np.array([0.299, 0.587, 0.114])  # RGB weights of the grey level


def augment_matrix(rng: np.random.Generator, aug: Augment, size: int) -> np.ndarray:
    """A random 2x3 geometric augmentation about the image centre."""
    c = (size - 1) / 2.0
    sx = sy = rng.uniform(aug.scale[0], aug.scale[1]) if aug.scale else 1.0
    if aug.flip and rng.random() < 0.5:
        sx = -sx
    if aug.vflip and rng.random() < 0.5:
        sy = -sy
    angle = math.radians(rng.uniform(-aug.rotate, aug.rotate)) if aug.rotate else 0.0
    dx, dy = (rng.uniform(-aug.shift, aug.shift, 2) * size) if aug.shift else (0.0, 0.0)
    cos, sin = math.cos(angle), math.sin(angle)
    # rows grow downwards: a CCW-on-screen rotation is [[cos, sin], [-sin, cos]]
    linear = np.array([[cos, sin], [-sin, cos]]) @ np.diag([sx, sy])
    offset = np.array([c + dx, c + dy]) - linear @ np.array([c, c])
    return np.concatenate([linear, offset[:, None]], axis=1)


def colour_matrix(rng: np.random.Generator, aug: Augment, image: np.ndarray) -> np.ndarray | None:
    """A random 3x4 colour transform (brightness, contrast about the mean grey, saturation)
    for ``cv2.transform`` on an RGB uint8 image; None when colour jitter is off."""
    if not (aug.brightness or aug.contrast or aug.saturation):
        return None
    b = rng.uniform(1 - aug.brightness, 1 + aug.brightness)
    c = rng.uniform(1 - aug.contrast, 1 + aug.contrast)
    s = rng.uniform(1 - aug.saturation, 1 + aug.saturation)
    mean_grey = float(np.dot(cv2.mean(image)[:3], _LUMA))
    mix = s * np.eye(3) + (1 - s) * np.outer(np.ones(3), _LUMA)
    linear = mix * (c * b)
    offset = np.full(3, (1 - c) * b * mean_grey)
    return np.concatenate([linear, offset[:, None]], axis=1)


def augment_sample(image: np.ndarray, grasps: np.ndarray, classes: np.ndarray,
                   instances: np.ndarray, aug: Augment, rng: np.random.Generator,
                   negatives: np.ndarray | None = None):
    """Augment one sample (image (S, S, 3) uint8; grasps (N, 5)); returns the new image, the
    kept grasps, classes and instances, and the optional (K, 5) ``negatives`` moved the same
    way (those whose centre leaves the image dropped; None when none were given)."""
    size = image.shape[0]
    m = augment_matrix(rng, aug, size)
    colour = colour_matrix(rng, aug, image)
    moved = geometry.transform_grasps(grasps, m)
    keep = transforms.centres_inside(moved, size)
    if keep.any():
        image = cv2.warpAffine(image, m, (size, size), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        grasps, classes, instances = moved[keep], classes[keep], instances[keep]
        if negatives is not None and len(negatives):
            negatives = geometry.transform_grasps(negatives, m)
            negatives = negatives[transforms.centres_inside(negatives, size)]
    if colour is not None:
        image = cv2.transform(image, colour)
    return image, grasps, classes, instances, negatives
