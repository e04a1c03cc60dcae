"""K-fold cross-validation of a training recipe on a Cornell-layout folder
(``experiments.cv``), in four steps: :mod:`.plan` (which images each fold tests, each fold's
config, ``plan.json``), :mod:`.run` (train the folds, resumable, one lock a fold),
:mod:`.score` (each fold's final parameters on its held-out raw images) and :mod:`.report`
(``cv.json``, ``cv.md``, ``cv.png``: mean +- sample std over folds, pooled accuracy).

Every fold is trained from scratch and scored with its **final** parameters (the latest
checkpoint, never the best-on-validation one). The names below are the public interface.
"""

from graspformer_jax.studies.cv.plan import (
    CV_JSON,
    CV_MD,
    CV_PNG,
    DEFAULT_SOURCE,
    FOLD_FILENAME,
    LOCK_FILENAME,
    PLAN_FILENAME,
    CVError,
    CVPlan,
    EvalOptions,
    FoldPlan,
    check_plan,
    fold_config,
    load_plan,
    make_plan,
    plan_folds,
    save_or_check_plan,
)
from graspformer_jax.studies.cv.report import collect, format_markdown, summarise
from graspformer_jax.studies.cv.run import (
    check_fold_data,
    fold_status,
    progress_line,
    run_cv,
    run_fold,
    shared_pretraining,
)
from graspformer_jax.studies.cv.score import (
    Variant,
    add_variants,
    evaluate_fold,
    final_parameters,
    parse_variant,
)

__all__ = [
    "CV_JSON", "CV_MD", "CV_PNG", "DEFAULT_SOURCE", "FOLD_FILENAME", "LOCK_FILENAME",
    "PLAN_FILENAME", "CVError",
    "CVPlan", "EvalOptions", "FoldPlan", "Variant", "add_variants", "check_fold_data",
    "check_plan", "collect", "evaluate_fold", "final_parameters", "fold_config", "fold_status",
    "format_markdown", "load_plan", "make_plan", "parse_variant", "plan_folds", "progress_line",
    "run_cv", "run_fold", "save_or_check_plan", "shared_pretraining", "summarise",
]
