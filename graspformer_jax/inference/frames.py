"""Images to predict on: files, folders as the datasets lay them out, or the frames of a video
(as a robot's loop reads a camera; OpenCV decodes the file, so any camera recording works).

    for label, rgb in frames.iter_frames("run.mp4"):   # or a folder of images
        grasps = predictor.predict(rgb)

A folder stands for its RGB images (:func:`folder_images`): a VMRD tree's ``JPEGImages/``, a
Cornell folder's ``pcdNNNNr.png`` (its ``pcdNNNNd.tiff`` depth left out), a Jacquard folder's
``*_RGB.png`` (its depth and mask images left out), else every image file in it; a folder
holding no image file but folders (a Cornell root and its ``01``...``10``, a Jacquard root and
its object folders) stands for theirs. What was left out is said in a note.

Frames come out as (H, W, 3) uint8 **RGB** arrays, as ``Predictor.predict`` expects.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from graspformer_jax.data.readers import cornell, jacquard, vmrd
from graspformer_jax.data.readers.sample import DataError, read_rgb
from graspformer_jax.inference.predictor import InferenceError

#: File suffixes read as images when a folder is given (lower case).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
_CORNELL_RGB = re.compile(rf"^pcd\d{{4}}{re.escape(cornell.RGB_ENDING)}$")
_CORNELL_DEPTH = re.compile(rf"^pcd\d{{4}}{re.escape(cornell.DEPTH_ENDING)}$")


def _image_files_in(folder: Path) -> list[Path]:
    """The image files directly in ``folder`` (by suffix), sorted by name."""
    return sorted(p for p in folder.iterdir() if p.is_file()
                  and p.suffix.lower() in IMAGE_SUFFIXES)


def _left_out_kind(name: str) -> str:
    """What a dataset image that is not RGB is: ``depth``, ``mask`` or ``other``."""
    if _CORNELL_DEPTH.match(name) or name.endswith(tuple(f"_{e}" for e in jacquard.DEPTH_ENDINGS)):
        return "depth"
    return "mask" if name.endswith(f"_{jacquard.MASK_ENDING}") else "other"


def dataset_rgb(files: list[Path]) -> tuple[str | None, list[Path], Counter]:
    """``(layout, RGB images, Counter of the left-out kinds)`` of one folder's image files:
    Cornell's ``pcdNNNNr.png``, Jacquard's ``*_RGB.png``, else (layout None) all of them."""
    for layout, is_rgb in (("Cornell", lambda n: bool(_CORNELL_RGB.match(n))),
                           ("Jacquard", lambda n: n.endswith(f"_{jacquard.RGB_ENDING}"))):
        rgb = [f for f in files if is_rgb(f.name)]
        if rgb:
            return layout, rgb, Counter(_left_out_kind(f.name) for f in files if f not in rgb)
    return None, list(files), Counter()


_PATTERNS = {"Cornell": f"pcdNNNN{cornell.RGB_ENDING}", "Jacquard": f"*_{jacquard.RGB_ENDING}"}


def _note(folder: Path, layout: str, n: int, left: Counter) -> str:
    """``<folder>: a Cornell folder: its 70 RGB images (pcdNNNNr.png); left out 70 depth
    images (not RGB)``."""
    text = f"{folder}: a {layout} folder: its {n} RGB image{'s' * (n != 1)} ({_PATTERNS[layout]})"
    if left:
        kinds = ", ".join(f"{k} {kind} image{'s' * (k != 1)}" for kind, k in sorted(left.items()))
        text += f"; left out {kinds} (not RGB)"
    return text


def folder_images(folder) -> tuple[list[Path], list[str]]:
    """``(image paths, notes)`` that ``folder`` stands for (see the module docstring);
    InferenceError when it holds no image file."""
    folder = Path(folder)
    if (folder / vmrd.IMAGE_DIR).is_dir():
        paths = _image_files_in(folder / vmrd.IMAGE_DIR)
        notes = [f"{folder}: a VMRD folder: its {len(paths)} images in {vmrd.IMAGE_DIR}/"]
    else:
        files = _image_files_in(folder)
        parts = [folder] if files else sorted(d for d in folder.iterdir() if d.is_dir())
        found = [(d, *dataset_rgb(files if d is folder else _image_files_in(d))) for d in parts]
        paths = [p for _, _, rgb, _ in found for p in rgb]
        layouts = {layout for _, layout, _, _ in found if layout}
        notes = [_note(folder, layout, sum(len(r) for _, a, r, _ in found if a == layout),
                       sum((c for _, a, _, c in found if a == layout), Counter()))
                 for layout in sorted(layouts)]
    if not paths:
        raise InferenceError(f"{folder}: no image files in it ({', '.join(IMAGE_SUFFIXES)})")
    return paths, notes


def expand_images(paths) -> tuple[list[Path], list[str]]:
    """``(image paths, notes)``: ``paths`` with every folder replaced by the images it stands
    for (:func:`folder_images`)."""
    out: list[Path] = []
    notes: list[str] = []
    for p in map(Path, paths):
        if p.is_dir():
            found, said = folder_images(p)
            out += found
            notes += said
        else:
            out.append(p)
    return out, notes


def read_images(paths) -> tuple[list[Path], list[np.ndarray], list[str]]:
    """``(paths read, their (H, W, 3) uint8 RGB images, why each other one was not)``: a
    missing or undecodable file is named, the rest are read."""
    kept, images, failed = [], [], []
    for path in paths:
        try:
            images.append(read_rgb(path))
            kept.append(Path(path))
        except DataError as err:
            failed.append(str(err))
    return kept, images, failed


def iter_frames(source, *, on_note: Callable[[str], None] | None = None,
                on_skip: Callable[[str], None] | None = None
                ) -> Iterator[tuple[str, np.ndarray]]:
    """``(label, rgb)`` per frame of ``source``: a folder (the images it stands for, in name
    order, label = file name; each note given to ``on_note``) or a video file (label =
    ``frame <index>``). A folder's image that cannot be read goes to ``on_skip`` (its
    reason), or raises its DataError without one. InferenceError when the source cannot be
    opened."""
    source = Path(source)
    if source.is_dir():
        paths, notes = folder_images(source)
        for note in notes:
            if on_note is not None:
                on_note(note)
        for path in paths:
            try:
                rgb = read_rgb(path)
            except DataError as err:
                if on_skip is None:
                    raise
                on_skip(str(err))
                continue
            yield path.name, rgb
        return
    if not source.is_file():
        raise InferenceError(f"{source}: no such video file or image folder")
    yield from _video_frames(source)


def _video_frames(source: Path) -> Iterator[tuple[str, np.ndarray]]:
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
