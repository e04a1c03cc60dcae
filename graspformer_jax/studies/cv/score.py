"""Scoring a fold: the **final** parameters of its training run (the latest checkpoint, never
the best-on-validation one; the EMA when the run keeps one) on its held-out raw images,
through ``evaluation.report.evaluate`` (label-free crop, predictions mapped back and compared
with all of each image's ground truth), as ``experiments.eval`` does; alone, as an ensemble
with other runs of the same model, or as a variant (raw parameters, TTA, box voting). A plan
with further sources scores each source's held-out items apart (the record's ``parts``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from graspformer_jax.data.readers import cornell
from graspformer_jax.evaluation import report as report_lib
from graspformer_jax.evaluation.decode import DecodeSettings, check_vote_iou
from graspformer_jax.inference import live
from graspformer_jax.inference.tta import parse_spec, with_tta
from graspformer_jax.studies.cv.plan import CVError, CVPlan, fold_config
from graspformer_jax.training.checkpoints import load_for_inference, resolve_checkpoint
from graspformer_jax.training.rundir import CHECKPOINTS_DIR


def held_out_items(src, ids, crop=None):
    """The items ``ids`` (stems: ``pcdNNNN``, crop stems) of the raw folder ``src`` as an
    ``evaluation.report`` source (the layout's own crop unless ``crop``)."""
    source = report_lib.open_source(src, crop=crop)
    wanted = set(ids)
    return report_lib.SubsetSource(source, [i for i, sid in enumerate(source.ids)
                                            if sid.rsplit("/", 1)[-1] in wanted])


def held_out_source(plan: CVPlan, fold: int):
    """The fold's held-out images of the main folder, cropped as its training run crops them
    (the recipe's ``data.crop``, else the layout's default)."""
    crop = fold_config(plan, fold).data.crop
    if crop is None and plan.layout == "cornell":
        crop = cornell.CORNELL_CROP
    return held_out_items(plan.src, plan.folds[fold].test_ids, crop)


def score_more(plan: CVPlan, fold: int, predictor, out_dir: Path | None) -> dict:
    """``{name: evaluation}`` of the predictor on each further source's held-out items."""
    parts = {}
    for more in plan.more:
        parts[more.name] = report_lib.evaluate(
            predictor, held_out_items(more.src, more.test_ids[fold]), k=plan.eval.k,
            progress=False, n_pictures=plan.eval.pictures if out_dir else 0,
            pictures_dir=None if out_dir is None else out_dir / more.name)
    return parts


#: The fields of an evaluation kept per source in a fold record's ``parts``.
PART_FIELDS = ("accuracy", "top_k_accuracy", "n_images", "grid")


def final_parameters(train_dir: Path, *, ema: bool = True):
    """``(step, predictor config, params)`` of the run's **latest** checkpoint (the final
    parameters; its EMA parameters when the run keeps them, unless ``ema=False``)."""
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
            tta = parse_spec(part[4:]).text
        elif part.startswith("vote:"):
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
    opts = plan.eval
    raw, tta, vote = parse_variant(variant) if variant else Variant(tta=opts.tta)
    step, cfg, predictor = _fold_predictor(plan, train_dir, members, raw, vote)
    if tta:
        predictor = with_tta(predictor, tta)
    result = report_lib.evaluate(predictor, held_out_source(plan, fold), k=opts.k,
                                 progress=False, n_pictures=opts.pictures if out_dir else 0,
                                 pictures_dir=out_dir)
    ema = getattr(cfg.optim, "ema_decay", 0.0) > 0 and not raw
    record = {"evaluated_step": step, "which": "latest", "params": "ema" if ema else "raw",
              "tta": tta, "vote_iou": vote, **result}
    if plan.more:  # each source apart, the headline and every variant
        parts = {plan.source_name: result, **score_more(plan, fold, predictor, out_dir)}
        record["parts"] = {name: {k: r[k] for k in PART_FIELDS} for name, r in parts.items()}
    return record


def _fold_predictor(plan: CVPlan, train_dir: Path, members: Sequence[Path], raw: bool,
                    vote: float | None):
    """``(step, config, predictor)`` of ``train_dir``'s final parameters, alone or with the
    ``members``' (an ensemble; each must hold the same model at the same image size)."""
    step, cfg, params = final_parameters(train_dir, ema=not raw)
    settings = DecodeSettings(score_threshold=plan.eval.score_threshold,
                              nms_iou=plan.eval.nms_iou, max_grasps=None, vote_iou=vote)
    where = f"{train_dir / CHECKPOINTS_DIR} step {step}"
    if not members:
        return step, cfg, live.from_params(cfg.model, params, cfg.data.image_size,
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
    return step, cfg, live.ensemble_from_params(
        cfg.model, trees, cfg.data.image_size, top_k=plan.eval.candidates, names=names,
        settings=settings, description=f"ensemble of {len(trees)}: {where}, ...")


def add_variants(record: dict, plan: CVPlan, fold: int, train_dir: Path,
                 variants: Sequence[str], members: Sequence[Path] = ()) -> bool:
    """Evaluate the ``variants`` a fold record lacks (in place); True when any was added.
    ``members``: as in :func:`evaluate_fold`."""
    have = record.setdefault("variants", {})
    added = False
    for v in variants:
        if v not in have or (plan.more and "parts" not in have[v]):  # older: main source only
            r = evaluate_fold(plan, fold, train_dir, None, v, members)
            have[v] = {k: r[k] for k in ("accuracy", "top_k_accuracy", "grid", "params", "tta",
                                         "vote_iou", "evaluated_step", "n_images", "parts")
                       if k in r}
            added = True
    return added
