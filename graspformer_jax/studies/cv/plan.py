"""Planning a K-fold cross-validation of a training recipe on a Cornell-layout (or crop)
folder: which images each fold tests, each fold's TrainConfig, and ``<workdir>/plan.json`` (a
second run with other settings in the same workdir is refused).

Object-wise folds need an object id for every image (the packaged map covers the 70 shared
samples); without one they are refused, not approximated. Block folds (``--split block``) are
runs of consecutive scene ids, the recipe's ``data.test_fraction`` set apart first. A recipe
with ``data.more_sources`` (e.g. ``cornell_full_cpu``: Cornell frames and crops) is split
source by source with the same settings; each fold then tests every source's held-out block,
scored apart (:class:`MoreSource`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

from graspformer_jax import configs as config_lib
from graspformer_jax.data.prepare import choose_split, planned_split
from graspformer_jax.data.readers import cornell
from graspformer_jax.data.sources import resolve_source
from graspformer_jax.fileio import atomic_write_text

PLAN_FILENAME = "plan.json"
FOLD_FILENAME = "fold.json"
LOCK_FILENAME = "lock"
CV_JSON, CV_MD, CV_PNG = "cv.json", "cv.md", "cv.png"
#: The shared 70 Cornell samples (relative paths are tried from the working directory, then from
#: the repository root: ``data.sources.resolve_source``).
DEFAULT_SOURCE = "../shared/data/cornell_sample"
#: Never reached: the loop's own validation then runs only once, after the last step.
NO_PERIODIC_EVAL = 1_000_000_000


class CVError(ValueError):
    """A cross-validation that cannot be planned or does not fit an earlier one."""


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """How a fold's held-out images are decoded and scored (``experiments.eval``'s defaults):
    ``k`` is the k of the top-k accuracy, ``candidates`` the device candidates before NMS."""

    k: int = 5
    candidates: int = 100
    nms_iou: float = 0.5
    score_threshold: float = 0.0
    tta: str | None = None
    pictures: int = 2


@dataclasses.dataclass(frozen=True)
class FoldPlan:
    """One fold: its index, test image ids (``pcdNNNN``) and their object ids."""

    index: int
    test_ids: tuple[str, ...]
    test_objects: tuple[str, ...]
    train_objects: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class MoreSource:
    """A further source of the recipe (``data.more_sources``): its folder, its name in the
    reports (the folder's name), its layout and each fold's held-out items (stems)."""

    src: str
    name: str
    layout: str
    test_ids: tuple[tuple[str, ...], ...]


@dataclasses.dataclass(frozen=True)
class CVPlan:
    """Everything that defines a cross-validation (written to ``plan.json``). ``layout``:
    the main folder's (``cornell`` or ``multigrasp``); ``test_fraction``: the recipe's test
    block, set apart before the folds; ``more``: the further sources."""

    recipe: str
    overrides: tuple[str, ...]
    src: str
    split: str
    n_folds: int
    seed: int
    object_map: str | None
    eval: EvalOptions
    folds: tuple[FoldPlan, ...]
    layout: str = "cornell"
    test_fraction: float = 0.0
    more: tuple[MoreSource, ...] = ()

    def to_json(self) -> dict:
        """The plan as JSON; the fields a plain Cornell plan leaves at their defaults are left
        out, so plans written before they existed still match."""
        d = config_lib.to_dict(self)
        for key, default in (("layout", "cornell"), ("test_fraction", 0.0), ("more", [])):
            if d[key] == default:
                del d[key]
        return d

    @property
    def source_name(self) -> str:
        """The main source's name in the reports (its folder's name)."""
        return Path(self.src).name


def object_ids(stems: Sequence[Path], object_map: str | None) -> tuple[list[str], str]:
    """Object id per Cornell stem from ``object_map`` (else the packaged map) and a label of the
    map; raises CVError when an image has none (no guessing from image numbers)."""
    path = Path(object_map) if object_map is not None else cornell.EMBEDDED_CORNELL_OBJECTS
    if not path.is_file():
        raise CVError(f"{path}: object map not found")
    mapping = cornell.load_object_map(path)
    numbers = [s.name[3:] for s in stems]
    missing = [n for n in numbers if n not in mapping]
    if missing:
        raise CVError(f"{path}: no object id for {len(missing)} of the {len(numbers)} images "
                      f"(e.g. pcd{missing[0]}); object-wise folds need one for every image: pass "
                      "--object-map FILE ('<image id> <object id>' lines) or use --split image")
    return [mapping[n] for n in numbers], str(path)


def plan_folds(src: Path, n_folds: int, split: str, seed: int,
               object_map: str | None = None, test_fraction: float = 0.0) -> list[FoldPlan]:
    """The folds of a ``split``-wise (``"object"``, ``"image"`` or ``"block"``) ``n_folds``-fold
    split of the Cornell (or, for blocks, crop) folder ``src``, exactly as
    ``data.prepare.prepare_folder(fold=i)`` draws them."""
    if split == "block":
        return _block_folds(src, n_folds, seed, test_fraction)
    stems = cornell.find_cornell_stems(src)
    if len(stems) < n_folds:
        raise CVError(f"{src}: {len(stems)} Cornell samples cannot make {n_folds} folds")
    if split == "object":
        groups, _ = object_ids(stems, object_map)
    elif split == "image":
        groups = [s.name for s in stems]  # for the report only: every image its own "object"
    else:
        raise CVError(f"unknown split {split!r} (use object, image or block)")
    folds = []
    for f in range(n_folds):
        try:
            train, test = choose_split(len(stems), method=split, val_fraction=0.0, seed=seed,
                                       fold=f, folds=n_folds,
                                       groups=groups if split == "object" else None)
        except ValueError as err:
            raise CVError(f"{src}: {err}") from err
        folds.append(FoldPlan(f, tuple(stems[i].name for i in test),
                              tuple(sorted({groups[i] for i in test})),
                              tuple(sorted({groups[i] for i in train}))))
    return folds


def block_items(src, n_folds: int, seed: int, test_fraction: float):
    """``(layout, item names, [(train, test) indices per fold], test-block indices)`` of block
    folds of a Cornell or crop folder (``data.prepare.planned_split``); CVError when it
    cannot be split so."""
    runs = []
    try:
        for f in range(n_folds):
            layout, names, train, val, test_block = planned_split(
                src, split="block", seed=seed, fold=f, folds=n_folds,
                test_fraction=test_fraction)
            runs.append((train, val))
    except ValueError as err:
        raise CVError(f"{src}: {err}") from err
    return layout, names, runs, test_block


def _block_label(names: Sequence[str]) -> str:
    """``pcd0100..pcd0125``: the first and last item of a block."""
    return f"{names[0]}..{names[-1]}" if names else "-"


def _block_folds(src: Path, n_folds: int, seed: int, test_fraction: float) -> list[FoldPlan]:
    _, names, runs, _ = block_items(src, n_folds, seed, test_fraction)
    folds = []
    for f, (_, test) in enumerate(runs):
        blocks = [_block_label([names[i] for i in test])]
        others = [_block_label([names[i] for i in part]) for g, (_, part) in enumerate(runs)
                  if g != f]
        folds.append(FoldPlan(f, tuple(names[i] for i in test), tuple(blocks), tuple(others)))
    return folds


def more_sources(sources: Sequence[str], n_folds: int, split: str, seed: int,
                 test_fraction: float) -> tuple[MoreSource, ...]:
    """The recipe's further sources with each fold's held-out items (block folds only)."""
    if sources and split != "block":
        raise CVError(f"a recipe with data.more_sources is cross-validated by blocks of scene "
                      f"ids (--split block), not {split!r}")
    out = []
    for source in sources:
        root = resolve_source(source)
        layout, names, runs, _ = block_items(root, n_folds, seed, test_fraction)
        out.append(MoreSource(str(root.resolve()), root.name, layout,
                              tuple(tuple(names[i] for i in test) for _, test in runs)))
    return tuple(out)


def check_plan(folds: Sequence[FoldPlan], all_ids: Sequence[str]) -> None:
    """Folds must test every image exactly once and share no object between train and test."""
    tested = [i for f in folds for i in f.test_ids]
    if sorted(tested) != sorted(all_ids):
        raise CVError("the folds do not test every image exactly once")
    for f in folds:
        shared = set(f.test_objects) & set(f.train_objects)
        if shared:
            raise CVError(f"fold {f.index}: objects {sorted(shared)} are in train and test")


def make_plan(recipe: str, overrides: Sequence[str], *, src: str = DEFAULT_SOURCE,
              split: str = "object", n_folds: int = 5, seed: int = 0,
              object_map: str | None = None, eval_options: EvalOptions = EvalOptions()) -> CVPlan:
    """Plan a cross-validation (validates the recipe and overrides on the way)."""
    if n_folds < 2:
        raise CVError(f"--folds must be >= 2, got {n_folds}")
    data = config_lib.build_config(recipe, overrides).data
    root = resolve_source(src)
    test_fraction = data.test_fraction if split == "block" else 0.0
    folds = plan_folds(root, n_folds, split, seed, object_map, test_fraction)
    layout = "cornell"
    if split == "block":  # every item is tested once, but those of the test block
        layout, names, _, test_block = block_items(root, n_folds, seed, test_fraction)
        kept = [n for i, n in enumerate(names) if i not in set(test_block.tolist())]
    else:
        kept = [s.name for s in cornell.find_cornell_stems(root)]
    check_plan(folds, kept)
    plan = CVPlan(recipe, tuple(overrides), str(root.resolve()), split, n_folds, seed,
                  None if object_map is None else str(Path(object_map).resolve()),
                  eval_options, tuple(folds), layout, test_fraction,
                  more_sources(data.more_sources, n_folds, split, seed, test_fraction))
    fold_config(plan, 0)  # bad recipes / keys fail here, before any work
    return plan


def fold_config(plan: CVPlan, fold: int) -> config_lib.TrainConfig:
    """The fold's TrainConfig: the recipe, the overrides, then the fold's data settings."""
    data = [f"data.source={plan.src}", "data.shards=None", f"data.split={plan.split}",
            f"data.fold={fold}", f"data.folds={plan.n_folds}", f"data.split_seed={plan.seed}",
            f"data.object_map={plan.object_map}", f"loop.eval_every={NO_PERIODIC_EVAL}"]
    return config_lib.build_config(plan.recipe, list(plan.overrides) + data)


def save_or_check_plan(plan: CVPlan, workdir: Path) -> None:
    """Write ``plan.json``, or check that the one already there is the same plan."""
    path = workdir / PLAN_FILENAME
    new = json.loads(json.dumps(plan.to_json()))
    if path.exists():
        old = json.loads(path.read_text())
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise CVError(f"{path}: an earlier cross-validation here used other settings "
                          f"({', '.join(diff)}); use another --workdir")
        return
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(new, indent=2) + "\n")


def load_plan(workdir: Path) -> CVPlan:
    """The plan stored in ``workdir`` (for ``--collect``)."""
    path = workdir / PLAN_FILENAME
    if not path.is_file():
        raise CVError(f"{workdir}: no {PLAN_FILENAME} (not a cross-validation workdir)")
    d = json.loads(path.read_text())
    folds = tuple(FoldPlan(f["index"], tuple(f["test_ids"]), tuple(f["test_objects"]),
                           tuple(f["train_objects"])) for f in d["folds"])
    more = tuple(MoreSource(m["src"], m["name"], m["layout"],
                            tuple(tuple(ids) for ids in m["test_ids"]))
                 for m in d.get("more", []))
    return CVPlan(d["recipe"], tuple(d["overrides"]), d["src"], d["split"], d["n_folds"],
                  d["seed"], d["object_map"], EvalOptions(**d["eval"]), folds,
                  d.get("layout", "cornell"), d.get("test_fraction", 0.0), more)
