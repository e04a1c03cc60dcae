"""VMRD (Visual Manipulation Relationship Dataset) reader.

Layout: ``JPEGImages/<id>.jpg``, ``Annotations/<id>.xml`` (VOC style; each ``object`` has
``name``, ``bndbox`` with 1-based ``xmin ymin xmax ymax``, ``index``, ``father`` and
``children`` holding ``<num>`` elements, optional ``difficult``), ``Grasps/<id>.txt`` (one
grasp a line: ``x1 y1 x2 y2 x3 y3 x4 y4 <objIndex> [more fields ignored]``, corner 1 -> 2 the
closing direction as in Cornell, the index matching an object's ``<index>``) and
``ImageSets/Main/{trainval,test}.txt``. Boxes are made 0-based by subtracting 1 from all four
coordinates. Each grasp carries its object's category (0..30, background excluded) and its
object's ``index`` as instance id.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from graspformer_jax import geometry
from graspformer_jax.data.readers.sample import (
    PROBLEMS,
    DataError,
    ReadReport,
    Sample,
    read_each,
    read_rgb,
    rectangle_problem,
    reject_rectangle,
)

#: The 31 VMRD categories in index order 0..30 (the background class is not counted).
VMRD_CLASSES = (
    "box", "banana", "notebook", "screwdriver", "toothpaste", "apple", "stapler",
    "mobile phone", "bottle", "pen", "mouse", "umbrella", "remote controller", "cans", "tape",
    "knife", "wrench", "cup", "charger", "badminton", "wallet", "wrist developer", "glasses",
    "pliers", "headset", "toothbrush", "card", "paper", "towel", "shaver", "watch",
)
CLASS_INDEX = {name: i for i, name in enumerate(VMRD_CLASSES)}
#: The folder of a VMRD tree that holds its images (``<id>.jpg``).
IMAGE_DIR = "JPEGImages"


@dataclasses.dataclass
class VMRDObject:
    """One annotated object: ``box`` xyxy 0-based pixels, ``category`` 0..30, ``index`` the
    VMRD object index, ``fathers`` / ``children`` object indices, ``difficult``."""

    name: str
    category: int
    box: tuple
    index: int
    fathers: tuple = ()
    children: tuple = ()
    difficult: bool = False


def _text(element, tag: str, where: str) -> str:
    child = element.find(tag)
    if child is None or child.text is None or not child.text.strip():
        raise DataError(f"{where}: missing <{tag}>", "malformed_annotation")
    return child.text.strip()


def _number(text: str, tag: str, where: str, kind=float):
    try:
        return kind(float(text)) if kind is int else kind(text)
    except ValueError as err:
        raise DataError(f"{where}: <{tag}> is not a number: {text!r}",
                        "malformed_annotation") from err


def _nums(element, tag: str, where: str) -> tuple:
    node = element.find(tag)
    if node is None:
        return ()
    return tuple(_number(n.text.strip(), f"{tag}/num", where, int)
                 for n in node.findall("num") if n.text and n.text.strip())


def parse_annotation(path) -> list[VMRDObject]:
    """Parse ``Annotations/<id>.xml`` into objects. Unknown tags are ignored; a broken XML,
    an unknown category, a missing field or a duplicate index raise ``DataError`` naming the
    file (and the object)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: annotation file is missing", "missing_annotation")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise DataError(f"{path}: broken XML ({err})", "malformed_annotation") from err
    objects, seen = [], set()
    for k, obj in enumerate(root.iter("object")):
        where = f"{path}: object {k + 1}"
        name = _text(obj, "name", where).lower()
        if name not in CLASS_INDEX:
            raise DataError(f"{where}: unknown category {name!r}", "unknown_category")
        box_node = obj.find("bndbox")
        if box_node is None:
            raise DataError(f"{where}: missing <bndbox>", "malformed_annotation")
        box = tuple(_number(_text(box_node, t, where), t, where) - 1.0
                    for t in ("xmin", "ymin", "xmax", "ymax"))
        if not (box[2] > box[0] and box[3] > box[1]):
            raise DataError(f"{where}: empty box {box}", "malformed_annotation")
        index = _number(_text(obj, "index", where), "index", where, int)
        if index in seen:
            raise DataError(f"{where}: duplicate object index {index}", "malformed_annotation")
        seen.add(index)
        difficult_node = obj.find("difficult")
        difficult = bool(difficult_node is not None and difficult_node.text and
                         _number(difficult_node.text.strip(), "difficult", where, int))
        objects.append(VMRDObject(name=name, category=CLASS_INDEX[name], box=box, index=index,
                                  fathers=_nums(obj, "father", where),
                                  children=_nums(obj, "children", where),
                                  difficult=difficult))
    return objects


def read_grasps(path, *, report: ReadReport | None = None,
                strict: bool = False) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Parse ``Grasps/<id>.txt`` -> ``(rects (N, 4, 2), object indices (N,), line numbers)``.
    A line with fewer than 9 fields or a non-numeric value raises ``DataError`` naming file and
    line; NaN or zero-size rectangles are skipped and counted (errors when ``strict``)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: grasp file is missing", "missing_label")
    rects, indices, lines = [], [], []
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue
        if len(fields) < 9:
            raise DataError(f"{path}:{lineno}: expected 'x1 y1 ... x4 y4 objIndex', got "
                            f"{raw.strip()!r}", "malformed_label")
        try:
            coords = np.array([float(v) for v in fields[:8]]).reshape(4, 2)
            index = float(fields[8])
        except ValueError as err:
            raise DataError(f"{path}:{lineno}: non-numeric value in {raw.strip()!r}",
                            "malformed_label") from err
        if not index.is_integer():
            raise DataError(f"{path}:{lineno}: object index {fields[8]!r} is not an integer",
                            "malformed_label")
        reason = rectangle_problem(coords)
        if reason is not None:
            reject_rectangle(report, reason, f"{path}:{lineno}: rectangle with "
                             f"{PROBLEMS[reason]}", strict=strict)
            continue
        rects.append(coords)
        indices.append(int(index))
        lines.append(lineno)
    return (np.asarray(rects, np.float64).reshape(-1, 4, 2), np.asarray(indices, np.int64),
            lines)


def read_image_set(root, name: str) -> list[str]:
    """Image ids listed in ``ImageSets/Main/<name>.txt`` (``trainval`` or ``test``)."""
    path = Path(root) / "ImageSets" / "Main" / f"{name}.txt"
    if not path.is_file():
        raise DataError(f"{path}: image set file is missing", "missing_source")
    return [line.split()[0] for line in path.read_text().splitlines() if line.strip()]


def find_vmrd_ids(root) -> list[str]:
    """Sorted ids that have an annotation file (``Annotations/*.xml``)."""
    folder = Path(root) / "Annotations"
    if not folder.is_dir():
        raise DataError(f"{folder}: VMRD annotation folder does not exist", "missing_source")
    return sorted(p.stem for p in folder.glob("*.xml"))


def read_vmrd_sample(root, image_id: str, *, report: ReadReport | None = None,
                     strict: bool = False, include_difficult: bool = True) -> Sample:
    """Read image ``image_id`` of the VMRD tree at ``root``. A grasp whose object index is
    not in the XML raises ``DataError`` naming the grasp file and line.
    ``include_difficult=False`` drops difficult objects and their grasps (counted)."""
    root = Path(root)
    xml_path = root / "Annotations" / f"{image_id}.xml"
    grasp_path = root / "Grasps" / f"{image_id}.txt"
    objects = parse_annotation(xml_path)
    rects, indices, lines = read_grasps(grasp_path, report=report, strict=strict)
    by_index = {o.index: o for o in objects}
    for idx, lineno in zip(indices, lines, strict=True):
        if int(idx) not in by_index:
            raise DataError(f"{grasp_path}:{lineno}: object index {int(idx)} is not in "
                            f"{xml_path.name} (indices {sorted(by_index)})", "unknown_object")
    if not include_difficult:
        hard = {o.index for o in objects if o.difficult}
        if hard:
            drop = np.isin(indices, list(hard))
            if report is not None and drop.any():
                report.skip_rectangle("difficult_object", f"{grasp_path}: {int(drop.sum())} "
                                      "grasps of difficult objects skipped", int(drop.sum()))
            rects, indices = rects[~drop], indices[~drop]
            objects = [o for o in objects if not o.difficult]
    if len(rects) == 0:
        raise DataError(f"{grasp_path}: no valid grasp", "no_positive_grasp")
    image = read_rgb(root / IMAGE_DIR / f"{image_id}.jpg")
    grasps = geometry.rectangles_to_grasps(rects)
    classes = np.array([by_index[int(i)].category for i in indices], np.int32)
    return Sample(
        image=image, grasps=grasps, classes=classes, instances=indices.astype(np.int32),
        source_id=f"vmrd/{image_id}",
        boxes=np.array([o.box for o in objects], np.float64).reshape(-1, 4),
        box_classes=np.array([o.category for o in objects], np.int32),
        box_instances=np.array([o.index for o in objects], np.int32))


def iter_vmrd(root, image_ids=None, *, report: ReadReport | None = None, strict: bool = False,
              include_difficult: bool = True):
    """Yield Samples for ``image_ids`` (default: every annotated image); bad images are
    skipped with a message in ``report`` (``strict`` raises)."""
    report = report if report is not None else ReadReport()
    image_ids = find_vmrd_ids(root) if image_ids is None else image_ids
    yield from read_each(image_ids, lambda image_id: read_vmrd_sample(
        root, image_id, report=report, strict=strict, include_difficult=include_difficult),
        report, strict=strict)
