"""K-fold cross-validation of a training recipe on a Cornell-layout folder.

Every fold is trained from scratch with the recipe (``loop.train`` in ``<workdir>/fold<i>/train``,
its shards prepared there from the raw folder with ``data.fold = i``) and scored on its held-out
images with the **final** parameters (the latest checkpoint, never the best-on-validation one):
``evaluation.report.evaluate`` on the raw held-out images (label-free crop, predictions mapped
back and compared with all of each image's ground truth), as ``experiments.eval`` does.

Bookkeeping in ``<workdir>``:

* ``plan.json``: the recipe, overrides, split, seed, source and every fold's test images; a
  second run with other settings is refused (use another workdir).
* ``fold<i>/fold.json``: the fold's result, written last (atomically); a fold that has one is not
  redone. A killed fold resumes from its last checkpoint (or restarts when it had none); a fold
  being run by another live process (``fold<i>/lock``) is left to it.
* ``cv.json``, ``cv.md``, ``cv.png``: mean +- standard deviation over the finished folds (sample
  std, ddof 1), pooled accuracy over all test images, and per-fold rows.

Object-wise folds need an object id for every image (the packaged map covers the 70 shared
samples); without one they are refused, not approximated.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from graspformer_jax import configs as config_lib
from graspformer_jax import environment
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.progress import format_duration
from graspformer_jax.training.rundir import (
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    MACHINES_FILE,
    PRETRAIN_DIR,
    RESULT_FILE,
)

PLAN_FILENAME = "plan.json"
FOLD_FILENAME = "fold.json"
LOCK_FILENAME = "lock"
CV_JSON, CV_MD, CV_PNG = "cv.json", "cv.md", "cv.png"
#: The shared 70 Cornell samples (relative paths are tried from the working directory, then from
#: the repository root: ``loop.resolve_source``).
DEFAULT_SOURCE = "../shared/data/cornell_sample"
#: Never reached: the loop's own validation then runs only once, after the last step.
NO_PERIODIC_EVAL = 1_000_000_000


class CVError(ValueError):
    """A cross-validation that cannot be planned or does not fit an earlier one."""


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """How a fold's held-out images are decoded and scored (``experiments.eval``'s defaults)."""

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
class CVPlan:
    """Everything that defines a cross-validation (written to ``plan.json``)."""

    recipe: str
    overrides: tuple[str, ...]
    src: str
    split: str
    n_folds: int
    seed: int
    object_map: str | None
    eval: EvalOptions
    folds: tuple[FoldPlan, ...]

    def to_json(self) -> dict:
        return config_lib.to_dict(self)


# ----------------------------------------------------------------------------- planning


def object_ids(stems: Sequence[Path], object_map: str | None) -> tuple[list[str], str]:
    """Object id per Cornell stem from ``object_map`` (else the packaged map) and a label of the
    map; raises CVError when an image has none (no guessing from image numbers)."""
    from graspformer_jax.data.readers import cornell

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
               object_map: str | None = None) -> list[FoldPlan]:
    """The folds of a ``split``-wise (``"object"`` or ``"image"``) ``n_folds``-fold split of the
    Cornell folder ``src``, exactly as ``data.prepare.prepare_cornell(fold=i)`` draws them."""
    from graspformer_jax.data.prepare import choose_split
    from graspformer_jax.data.readers import cornell

    stems = cornell.find_cornell_stems(src)
    if len(stems) < n_folds:
        raise CVError(f"{src}: {len(stems)} Cornell samples cannot make {n_folds} folds")
    if split == "object":
        groups, _ = object_ids(stems, object_map)
    elif split == "image":
        groups = [s.name for s in stems]  # for the report only: every image its own "object"
    else:
        raise CVError(f"unknown split {split!r} (use object or image)")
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
    from graspformer_jax.data.readers import cornell
    from graspformer_jax.training.loop import resolve_source

    if n_folds < 2:
        raise CVError(f"--folds must be >= 2, got {n_folds}")
    root = resolve_source(src)
    folds = plan_folds(root, n_folds, split, seed, object_map)
    check_plan(folds, [s.name for s in cornell.find_cornell_stems(root)])
    plan = CVPlan(recipe, tuple(overrides), str(root.resolve()), split, n_folds, seed,
                  None if object_map is None else str(Path(object_map).resolve()),
                  eval_options, tuple(folds))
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
    return CVPlan(d["recipe"], tuple(d["overrides"]), d["src"], d["split"], d["n_folds"],
                  d["seed"], d["object_map"], EvalOptions(**d["eval"]), folds)


# ----------------------------------------------------------------------------- one fold


class LoadMonitor:
    """Samples ``os.getloadavg()[0]`` every ``interval`` seconds in a daemon thread."""

    def __init__(self, interval: float = 30.0):
        self.samples = [os.getloadavg()[0]]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval,), daemon=True)
        self._thread.start()

    def _run(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> dict:
        self._stop.set()
        self.samples.append(os.getloadavg()[0])
        return {"mean": round(statistics.fmean(self.samples), 2),
                "max": round(max(self.samples), 2), "samples": len(self.samples)}


def cpu_seconds() -> float:
    """User + system CPU seconds of this process so far. On a machine shared with other jobs
    the wall time of a fold says little; its CPU time over the core count estimates the wall
    time it would take on the same machine when quiet."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def acquire_lock(fold_dir: Path) -> bool:
    """Take ``fold_dir/lock`` (O_EXCL); a lock of a dead process on this host is taken over.
    False when a live process holds it."""
    fold_dir.mkdir(parents=True, exist_ok=True)
    path = fold_dir / LOCK_FILENAME
    me = {"pid": os.getpid(), "host": socket.gethostname()}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                owner = {}
            if owner.get("host") == me["host"] and not _pid_alive(int(owner.get("pid", -1))):
                path.unlink(missing_ok=True)  # a killed run's lock
                continue
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return True
    return False


def release_lock(fold_dir: Path) -> None:
    (fold_dir / LOCK_FILENAME).unlink(missing_ok=True)


def fold_status(plan: CVPlan, fold: int, workdir: Path) -> str:
    """``done``, ``running`` (locked by a live process), ``interrupted`` or ``new``."""
    fold_dir = workdir / f"fold{fold}"
    if (fold_dir / FOLD_FILENAME).is_file():
        return "done"
    lock = fold_dir / LOCK_FILENAME
    if lock.exists():
        try:
            owner = json.loads(lock.read_text())
            if owner.get("host") != socket.gethostname() or _pid_alive(int(owner["pid"])):
                return "running"
        except (OSError, json.JSONDecodeError, KeyError, ValueError):
            return "running"
    return "interrupted" if (fold_dir / "train" / CONFIG_FILE).exists() else "new"


def held_out_source(plan: CVPlan, fold: int):
    """The fold's raw test images as an ``evaluation.report.RawSource``."""
    from graspformer_jax.data.readers import cornell
    from graspformer_jax.evaluation.report import RawSource

    wanted = set(plan.folds[fold].test_ids)
    stems = [s for s in cornell.find_cornell_stems(plan.src) if s.name in wanted]
    return RawSource("cornell", plan.src, stems, cornell.read_cornell_sample,
                     [cornell.cornell_source_id(s) for s in stems], cornell.CORNELL_CROP, False)


def check_fold_data(plan: CVPlan, fold: int, data_dir: Path) -> None:
    """The prepared validation shards must hold exactly the planned test images (a guard
    against the preparation and the plan drawing different folds)."""
    from graspformer_jax.data.shards import ShardSet

    got = sorted({sid.rsplit("/", 1)[-1] for sid in ShardSet(data_dir / "val").all_source_ids()})
    train = {sid.rsplit("/", 1)[-1] for sid in ShardSet(data_dir / "train").all_source_ids()}
    want = sorted(plan.folds[fold].test_ids)
    if got != want or train & set(want):
        raise CVError(f"{data_dir}: the prepared fold {fold} holds test images {got[:4]}..., "
                      f"the plan {want[:4]}... (or test images in train)")


def final_parameters(train_dir: Path, *, ema: bool = True):
    """``(step, predictor config, params)`` of the run's **latest** checkpoint (the final
    parameters; its EMA parameters when the run keeps them, unless ``ema=False``)."""
    from graspformer_jax.training.checkpoints import load_for_inference, resolve_checkpoint

    _, step = resolve_checkpoint(train_dir, "latest")
    cfg, params = load_for_inference(train_dir, which="latest", ema=ema)
    return step, cfg, params


class Variant(NamedTuple):
    """An extra evaluation of a fold's final checkpoint (:func:`parse_variant`)."""

    raw: bool = False
    tta: str | None = None
    vote_iou: float | None = None


def parse_variant(text: str) -> Variant:
    """``/``-joined parts: ``raw`` (the raw parameters of a run that keeps an EMA),
    ``tta:SPEC`` (test-time augmentation), ``vote:IOU`` (box voting in the decoding,
    ``decode.vote_boxes``), e.g. ``raw/tta:flip`` or ``vote:0.5``."""
    raw, tta, vote = False, None, None
    for part in text.split("/"):
        if part == "raw":
            raw = True
        elif part.startswith("tta:") and len(part) > 4:
            from graspformer_jax.evaluation.tta import parse_spec

            tta = parse_spec(part[4:]).text
        elif part.startswith("vote:"):
            from graspformer_jax.evaluation.decode import check_vote_iou

            try:
                vote = check_vote_iou(part[5:])
            except ValueError as err:
                raise CVError(f"variant {text!r}: {err}") from None
        else:
            raise CVError(f"variant {text!r}: use raw, tta:SPEC, vote:IOU or "
                          "such parts joined by / (e.g. raw/tta:flip)")
    return Variant(raw, tta, vote)


def evaluate_fold(plan: CVPlan, fold: int, train_dir: Path, out_dir: Path | None,
                  variant: str | None = None, members: Sequence[Path] = ()) -> dict:
    """Score the final parameters of ``train_dir`` on the fold's held-out images (the plan's
    evaluation, or a ``variant`` of it: see :func:`parse_variant`). ``members``: other runs of
    the same model whose final parameters form an ensemble with ``train_dir``'s
    (``inference.live.ensemble_from_params``)."""
    from graspformer_jax.evaluation import report as report_lib

    opts = plan.eval
    raw, tta, vote = parse_variant(variant) if variant else Variant(tta=opts.tta)
    step, cfg, predictor = _fold_predictor(plan, train_dir, members, raw, vote)
    if tta:
        from graspformer_jax.evaluation.tta import with_tta

        predictor = with_tta(predictor, tta)
    result = report_lib.evaluate(predictor, held_out_source(plan, fold), k=opts.k,
                                 progress=False, n_pictures=opts.pictures if out_dir else 0,
                                 pictures_dir=out_dir)
    ema = getattr(cfg.optim, "ema_decay", 0.0) > 0 and not raw
    return {"evaluated_step": step, "which": "latest", "params": "ema" if ema else "raw",
            "tta": tta, "vote_iou": vote, **result}


def _fold_predictor(plan: CVPlan, train_dir: Path, members: Sequence[Path], raw: bool,
                    vote: float | None):
    """``(step, config, predictor)`` of ``train_dir``'s final parameters, alone or with the
    ``members``' (an ensemble; each must hold the same model at the same image size)."""
    from graspformer_jax.inference import live as inference

    step, cfg, params = final_parameters(train_dir, ema=not raw)
    settings = inference.DecodeSettings(score_threshold=plan.eval.score_threshold,
                                        nms_iou=plan.eval.nms_iou, max_grasps=None,
                                        vote_iou=vote)
    where = f"{train_dir / CHECKPOINTS_DIR} step {step}"
    if not members:
        return step, cfg, inference.from_params(cfg.model, params, cfg.data.image_size,
                                                top_k=plan.eval.candidates, settings=settings,
                                                description=where)
    trees = [params]
    for member in members:
        _, other, member_params = final_parameters(member, ema=not raw)
        if (other.model, other.data.image_size) != (cfg.model, cfg.data.image_size):
            raise CVError(f"{member}: another model or image size than {train_dir}; an "
                          "ensemble's members must be one model")
        trees.append(member_params)
    names = [str(train_dir), *map(str, members)]
    return step, cfg, inference.ensemble_from_params(
        cfg.model, trees, cfg.data.image_size, top_k=plan.eval.candidates, names=names,
        settings=settings, description=f"ensemble of {len(trees)}: {where}, ...")


def add_variants(record: dict, plan: CVPlan, fold: int, train_dir: Path,
                 variants: Sequence[str], members: Sequence[Path] = ()) -> bool:
    """Evaluate the ``variants`` a fold record lacks (in place); True when any was added.
    ``members``: as in :func:`evaluate_fold`."""
    have = record.setdefault("variants", {})
    added = False
    for v in variants:
        if v not in have:
            r = evaluate_fold(plan, fold, train_dir, None, v, members)
            have[v] = {k: r[k] for k in ("accuracy", "top_k_accuracy", "grid", "params", "tta",
                                         "vote_iou", "evaluated_step", "n_images")}
            added = True
    return added


def shared_pretraining(plan: CVPlan, workdir: Path, log: Callable[[str], None]) -> str | None:
    """The folds' pretrained encoder: the recipe's pretraining (``pretrain.source``, from the
    recipe and overrides, never from a fold's data) trained once in ``<workdir>/pretrain``
    and reused by every fold (it sees none of the cross-validated images). None when the
    recipe pretrains nothing. Raises CVError while another process is training it."""
    from graspformer_jax.training import pretraining

    pre = pretraining.pretraining_config(config_lib.build_config(plan.recipe, plan.overrides))
    if pre is None:
        return None
    directory = workdir / PRETRAIN_DIR
    if not acquire_lock(directory):
        raise CVError(f"{directory}: another live process is training the folds' pretraining; "
                      "run this again once it is done")
    try:
        return str(pretraining.ensure_pretrained(pre, directory, log))
    finally:
        release_lock(directory)


def run_fold(plan: CVPlan, fold: int, workdir: Path, log: Callable[[str], None] = print,
             variants: Sequence[str] = ()) -> dict:
    """Train (or resume) and evaluate one fold; returns its ``fold.json`` record. A finished
    fold is read back, not redone (only ``variants`` it lacks are evaluated and added)."""
    from graspformer_jax.training import loop

    fold_dir = workdir / f"fold{fold}"
    done = fold_dir / FOLD_FILENAME
    if done.is_file():
        record = json.loads(done.read_text())
        if add_variants(record, plan, fold, fold_dir / "train", variants):
            atomic_write_text(done, json.dumps(record, indent=2) + "\n")
            log(f"fold {fold}: variants added: {', '.join(variants)}")
        return record
    if not acquire_lock(fold_dir):
        raise CVError(f"{fold_dir}: another live process is running this fold")
    try:
        train_dir = fold_dir / "train"
        trained_earlier = (train_dir / RESULT_FILE).exists()
        encoder = None if trained_earlier else shared_pretraining(plan, workdir, log)
        cfg = fold_config(plan, fold)
        cfg = cfg if encoder is None else dataclasses.replace(cfg, init_from=encoder)
        resume = (train_dir / CONFIG_FILE).exists()
        monitor, t0, cpu0 = LoadMonitor(), time.perf_counter(), cpu_seconds()
        if trained_earlier:
            log(f"fold {fold}: trained earlier, evaluating")
            trained = json.loads((train_dir / RESULT_FILE).read_text())
        else:
            log(f"fold {fold}: {'resuming' if resume else 'training'} "
                f"({len(plan.folds[fold].test_ids)} test images, objects "
                f"{', '.join(plan.folds[fold].test_objects)})")
            trained = dataclasses.asdict(loop.train(cfg, train_dir, resume=resume,
                                                    log=lambda t: log(f"fold {fold} {t}")))
        check_fold_data(plan, fold, train_dir / "data")
        t1 = time.perf_counter()
        result = evaluate_fold(plan, fold, train_dir, fold_dir / "eval")
        record = {"fold": fold, "test_ids": list(plan.folds[fold].test_ids),
                  "test_objects": list(plan.folds[fold].test_objects),
                  "train_seconds": trained["seconds"], "eval_seconds":
                  round(time.perf_counter() - t1, 2), "wall_seconds":
                  round(time.perf_counter() - t0, 2), "resumed": resume,
                  "load_average": monitor.stop(), "cpu_count": os.cpu_count(),
                  "cpu_seconds": round(cpu_seconds() - cpu0, 1),
                  "machines": environment.machines_of(train_dir / MACHINES_FILE),
                  "train_steps": trained["steps"], "final_losses": trained["final_losses"],
                  "monitor_val_accuracy": trained["val_accuracy"], **result}
        add_variants(record, plan, fold, train_dir, variants)
        atomic_write_text(done, json.dumps(record, indent=2) + "\n")
        log(f"fold {fold}: top-1 {record['accuracy']:.3f}, top-{record['k']} "
            f"{record['top_k_accuracy']:.3f} on {record['n_images']} images (final parameters, "
            f"step {record['evaluated_step']}); train {trained['seconds'] / 60:.1f} min, load "
            f"{record['load_average']['mean']}")
        return record
    finally:
        release_lock(fold_dir)


# ----------------------------------------------------------------------------- aggregate


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for one value)."""
    values = [float(v) for v in values]
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def summarise(plan: CVPlan, records: Sequence[dict]) -> dict:
    """cv.json's content: per-fold rows, mean +- std over folds, pooled accuracy."""
    records = sorted(records, key=lambda r: r["fold"])
    out = {"recipe": plan.recipe, "overrides": list(plan.overrides), "src": plan.src,
           "split": plan.split, "n_folds": plan.n_folds, "seed": plan.seed,
           "folds_done": len(records), "complete": len(records) == plan.n_folds,
           "eval": config_lib.to_dict(plan.eval), "parameters": "final (latest checkpoint)",
           "folds": [{k: r[k] for k in ("fold", "accuracy", "top_k_accuracy", "n_images",
                                        "test_objects", "evaluated_step", "train_seconds",
                                        "wall_seconds", "load_average")} for r in records]}
    if not records:
        return out
    for key in ("accuracy", "top_k_accuracy"):
        m, s = mean_std([r[key] for r in records])
        out[key] = {"mean": m, "std": s}
    n = sum(r["n_images"] for r in records)
    out["pooled"] = {"n_images": n,
                     "accuracy": sum(r["accuracy"] * r["n_images"] for r in records) / n,
                     "top_k_accuracy": sum(r["top_k_accuracy"] * r["n_images"]
                                           for r in records) / n}
    grids = np.array([r["grid"]["accuracy"] for r in records], np.float64)
    out["grid"] = {"angles_deg": records[0]["grid"]["angles_deg"],
                   "jaccards": records[0]["grid"]["jaccards"],
                   "mean": grids.mean(0).tolist(), "std": (grids.std(0, ddof=1) if len(records)
                                                          > 1 else 0 * grids[0]).tolist()}
    m, s = mean_std([r["train_seconds"] for r in records])
    out["train_seconds"] = {"mean": m, "std": s, "max": max(r["train_seconds"] for r in records)}
    out["load_average_mean"] = statistics.fmean(r["load_average"]["mean"] for r in records)
    cpu = [r["cpu_seconds"] for r in records if r.get("cpu_seconds")]
    if cpu:  # wall time on the same machine when quiet, estimated as CPU time / cores
        out["quiet_fold_minutes_estimate"] = max(cpu) / (records[0]["cpu_count"] or 1) / 60
    out["failures"] = [{"fold": r["fold"], **f} for r in records for f in r["failures"]]
    out["variants"] = summarise_variants(records)
    return out


def summarise_variants(records: Sequence[dict]) -> dict:
    """Per variant present in every record: mean +- std of top-1 / top-k over folds, the
    paired difference to the headline evaluation (variant minus headline, per fold) and the
    per-fold values (``folds``), so that two runs' variants can be paired by fold too."""
    names = set.intersection(*(set(r.get("variants", {})) for r in records)) if records else set()
    out = {}
    for name in sorted(names):
        vs = [r["variants"][name] for r in records]
        entry = {"params": vs[0]["params"], "tta": vs[0]["tta"],
                 "vote_iou": vs[0].get("vote_iou")}
        for key in ("accuracy", "top_k_accuracy"):
            m, s = mean_std([v[key] for v in vs])
            dm, ds = mean_std([v[key] - r[key] for v, r in zip(vs, records, strict=True)])
            entry[key] = {"mean": m, "std": s, "diff_mean": dm, "diff_std": ds}
        entry["folds"] = [{"fold": r["fold"], "accuracy": v["accuracy"],
                           "top_k_accuracy": v["top_k_accuracy"]}
                          for v, r in zip(vs, records, strict=True)]
        out[name] = entry
    return out


def _signed(fraction: float) -> str:
    """A difference in points with its sign (``+4.3``; ``0.0`` rather than ``-0.0``)."""
    points = round(100 * fraction, 1) + 0.0
    return f"{points:+.1f}" if points else "0.0"


def _variant_top1_by_fold(summary: dict) -> dict[str, dict[int, float]]:
    """{variant name: {fold: top-1}} from a summary's ``variants`` (empty where none)."""
    return {name: {f["fold"]: f["accuracy"] for f in v["folds"]}
            for name, v in summary.get("variants", {}).items()}


def format_markdown(summary: dict) -> str:
    """cv.md: the headline, the command's settings and the per-fold table."""
    k = summary["eval"]["k"]
    lines = [f"# Cross-validation of `{summary['recipe']}`", "",
             f"{summary['n_folds']}-fold {summary['split']}-wise cross-validation on "
             f"`{summary['src']}` (seed {summary['seed']}); overrides: "
             f"{' '.join(summary['overrides']) or 'none'}. Each fold trained from scratch and "
             "scored on its held-out images with its final parameters (latest checkpoint).",
             f"Folds finished: {summary['folds_done']} of {summary['n_folds']}.", ""]
    if "ensemble" in summary:
        e = summary["ensemble"]
        lines += [f"**An ensemble**, scored in each fold by the final parameters of "
                  f"{len(e['members'])} cross-validations of training seeds "
                  f"{', '.join(map(str, e['training_seeds']))} ({e['combination']}); its "
                  "training time a fold is the members' sum. Members: "
                  + ", ".join(f"`{m}`" for m in e["members"]) + ".", ""]
    if "accuracy" in summary:
        a, t = summary["accuracy"], summary["top_k_accuracy"]
        lines += [f"**top-1 {100 * a['mean']:.1f} ± {100 * a['std']:.1f} %**, top-{k} "
                  f"{100 * t['mean']:.1f} ± {100 * t['std']:.1f} % (mean ± sample std over "
                  f"folds); pooled over {summary['pooled']['n_images']} images: top-1 "
                  f"{100 * summary['pooled']['accuracy']:.1f} %, top-{k} "
                  f"{100 * summary['pooled']['top_k_accuracy']:.1f} %.", "",
                  f"Training per fold: {summary['train_seconds']['mean'] / 60:.1f} min mean, "
                  f"{summary['train_seconds']['max'] / 60:.1f} max (mean 1-min load average "
                  f"{summary['load_average_mean']:.1f})"
                  + (f"; CPU time / cores, the wall time when quiet, at most "
                     f"{summary['quiet_fold_minutes_estimate']:.1f} min a fold"
                     if "quiet_fold_minutes_estimate" in summary else "") + ".", ""]
    if summary.get("machines"):
        lines += ["Trained on: " + "; ".join(f"{label} ({', '.join(runs)})" for label, runs
                                             in summary["machines"].items()) + ".", ""]
    if summary.get("variants"):
        lines += ["Other evaluations of the same final checkpoints (difference: variant minus "
                  "headline, per fold):", "",
                  f"| variant | params | TTA | box voting | top-1 | top-{k} | top-1 diff | "
                  f"top-{k} diff |", "|---|---|---|---|---|---|---|---|"]
        for name, v in summary["variants"].items():
            a, t = v["accuracy"], v["top_k_accuracy"]
            vote = "-" if v.get("vote_iou") is None else f"IoU > {v['vote_iou']:g}"
            lines.append(f"| {name} | {v['params']} | {v['tta'] or '-'} | {vote} | "
                         f"{100 * a['mean']:.1f} ± {100 * a['std']:.1f} | "
                         f"{100 * t['mean']:.1f} ± {100 * t['std']:.1f} | "
                         f"{_signed(a['diff_mean'])} ± {100 * a['diff_std']:.1f} | "
                         f"{_signed(t['diff_mean'])} ± {100 * t['diff_std']:.1f} |")
        lines.append("")
    per_variant = _variant_top1_by_fold(summary)
    lines += [f"| fold | images | test objects | top-1 | top-{k} | "
              + "".join(f"top-1 {name} | " for name in per_variant) + "step | train min | load |",
              "|---|---|---|---|---|" + "---|" * len(per_variant) + "---|---|---|"]
    for r in summary["folds"]:
        lines.append(f"| {r['fold']} | {r['n_images']} | {', '.join(r['test_objects'])} | "
                     f"{100 * r['accuracy']:.1f} | {100 * r['top_k_accuracy']:.1f} | "
                     + "".join(f"{100 * by_fold[r['fold']]:.1f} | " if r["fold"] in by_fold
                               else "- | " for by_fold in per_variant.values())
                     + f"{r['evaluated_step']} | {r['train_seconds'] / 60:.1f} | "
                     f"{r['load_average']['mean']} |")
    if summary.get("failures"):
        lines += ["", "Top-1 failures:", ""]
        for f in summary["failures"]:
            extra = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                              for k, v in f.items() if k not in ("fold", "id", "reason"))
            lines.append(f"- fold {f['fold']} {f.get('id')}: {f['reason']} ({extra})")
    return "\n".join(lines) + "\n"


def plot_folds(summary: dict, path: Path) -> Path:
    """cv.png: per-fold top-1 and top-k bars with the mean +- std bands, and the per-fold top-1
    of up to six variants as black markers; the title names the overrides."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from graspformer_jax.viz import save_figure

    folds = summary["folds"]
    k = summary["eval"]["k"]
    x = np.arange(len(folds))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(folds) + 3), 4.5))
    for offset, key, name, colour in ((-0.2, "accuracy", "top-1", "C0"),
                                      (0.2, "top_k_accuracy", f"top-{k}", "C1")):
        ax.bar(x + offset, [100 * r[key] for r in folds], width=0.4, color=colour,
               label=name, edgecolor="black", linewidth=0.5)
        if key in summary:
            m, s = 100 * summary[key]["mean"], 100 * summary[key]["std"]
            ax.axhline(m, color=colour, linestyle="--", linewidth=1)
            ax.axhspan(m - s, m + s, color=colour, alpha=0.12,
                       label=f"{name} mean ± std {m:.1f} ± {s:.1f} %")
    for marker, (name, by_fold) in zip("D^vs<>", _variant_top1_by_fold(summary).items(),
                                       strict=False):  # the first six variants
        ax.plot(x - 0.2, [100 * by_fold.get(r["fold"], np.nan) for r in folds], marker,
                color="black", markersize=6, linestyle="none", label=f"top-1, {name}")
    ax.set_xticks(x, [f"fold {r['fold']}\n({r['n_images']} img)" for r in folds])
    ax.set_ylim(0, 105)
    ax.set_ylabel("rectangle accuracy on held-out images (%)")
    ax.set_title(f"{summary['recipe']}: {summary['n_folds']}-fold {summary['split']}-wise CV "
                 f"({summary['folds_done']} folds done)\noverrides: "
                 f"{' '.join(summary['overrides']) or 'none'}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def machines_used(workdir: Path, records: Sequence[dict]) -> dict[str, list[str]]:
    """``{machine label: ["pretraining", "fold 0", ...]}``: the machines the shared
    pretraining and each fold's training ran on (folds trained before machines were recorded
    are left out)."""
    runs = {"pretraining": environment.machines_of(workdir / PRETRAIN_DIR / MACHINES_FILE)}
    runs |= {f"fold {r['fold']}": r.get("machines") or [] for r in records}
    return environment.machines_by_label(runs)


def collect(plan: CVPlan, workdir: Path, extra: dict | None = None) -> dict:
    """Aggregate the finished folds into cv.json, cv.md and cv.png; returns the summary
    (``extra``: fields that replace or add to :func:`summarise`'s)."""
    records = [json.loads((workdir / f"fold{f.index}" / FOLD_FILENAME).read_text())
               for f in plan.folds if (workdir / f"fold{f.index}" / FOLD_FILENAME).is_file()]
    summary = summarise(plan, records) | {"machines": machines_used(workdir, records)}
    summary |= extra or {}
    atomic_write_text(workdir / CV_JSON, json.dumps(summary, indent=2) + "\n")
    atomic_write_text(workdir / CV_MD, format_markdown(summary))
    if records:
        plot_folds(summary, workdir / CV_PNG)
    return summary


# ----------------------------------------------------------------------------- driver


def progress_line(done: int, total: int, elapsed: float, spent: Sequence[float],
                  jobs: int = 1) -> str:
    """``cv: 2/5 folds, 0.06 folds/min, elapsed 33:10, ETA 49:45`` (rate from this run's
    folds; the ETA assumes ``jobs`` folds at a time)."""

    if spent:
        per_fold = statistics.fmean(spent)
        eta = per_fold * -(-(total - done) // max(jobs, 1))
        rate = 60.0 / per_fold * max(jobs, 1)
    else:
        eta, rate = float("nan"), float("nan")
    return (f"cv: {done}/{total} folds, {rate:.2f} folds/min, elapsed "
            f"{format_duration(elapsed)}, ETA {format_duration(eta)}")


def run_cv(plan: CVPlan, workdir: Path, *, folds: Sequence[int] | None = None,
           variants: Sequence[str] = (), log: Callable[[str], None] = print) -> dict:
    """Run the given folds (default: all) one after the other in this process, skipping the
    finished ones (adding the ``variants`` they lack) and those another process is running;
    collect after each fold."""
    for v in variants:
        parse_variant(v)  # bad variants fail before any work
    save_or_check_plan(plan, workdir)
    wanted = list(range(plan.n_folds)) if folds is None else list(folds)
    t0, spent = time.perf_counter(), []
    for f in wanted:
        status = fold_status(plan, f, workdir)
        if status == "running":
            log(f"fold {f}: run by another process, skipped")
            continue
        if status == "done":
            log(f"fold {f}: finished earlier, skipped")
            run_fold(plan, f, workdir, log, variants)  # only adds missing variants
            continue
        t_fold = time.perf_counter()
        run_fold(plan, f, workdir, log, variants)
        spent.append(time.perf_counter() - t_fold)
        summary = collect(plan, workdir)
        log(progress_line(summary["folds_done"], plan.n_folds, time.perf_counter() - t0, spent))
    return collect(plan, workdir)
