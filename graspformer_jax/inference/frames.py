"""Images to predict on: a folder of image files, or the frames of a video (as a robot's loop
reads a camera; OpenCV decodes the file, so any camera recording works).

    for label, rgb in frames.iter_frames("run.mp4"):   # or a folder of images
        grasps = predictor.predict(rgb)

Frames come out as (H, W, 3) uint8 **RGB** arrays, as ``Predictor.predict`` expects.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from graspformer_jax.data.readers.sample import read_rgb
from graspformer_jax.inference.predictor import InferenceError

#: File suffixes read as images when a folder is given (lower case).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def image_files(folder) -> list[Path]:
    """The image files directly in ``folder`` (by suffix, sorted by name); InferenceError
    when there is none."""
    folder = Path(folder)
    found = sorted(p for p in folder.iterdir() if p.is_file()
                   and p.suffix.lower() in IMAGE_SUFFIXES)
    if not found:
        raise InferenceError(f"{folder}: no image files in it ({', '.join(IMAGE_SUFFIXES)})")
    return found


def expand_images(paths) -> list[Path]:
    """Image paths with every folder among ``paths`` replaced by its image files."""
    out: list[Path] = []
    for p in map(Path, paths):
        out.extend(image_files(p) if p.is_dir() else [p])
    return out


def iter_frames(source) -> Iterator[tuple[str, np.ndarray]]:
    """``(label, rgb)`` per frame of ``source``: a folder (its image files in name order,
    label = file name) or a video file (label = ``frame <index>``). InferenceError when the
    source cannot be opened."""
    source = Path(source)
    if source.is_dir():
        for path in image_files(source):
            yield path.name, read_rgb(path)
        return
    if not source.is_file():
        raise InferenceError(f"{source}: no such video file or image folder")
    capture = cv2.VideoCapture(str(source))
    try:
        if not capture.isOpened():
            raise InferenceError(f"{source}: OpenCV cannot open it as a video")
        index = 0
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            yield f"frame {index}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
        if index == 0:
            raise InferenceError(f"{source}: OpenCV read no frame from it")
    finally:
        capture.release()
