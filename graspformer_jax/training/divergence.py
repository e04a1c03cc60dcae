"""Why a training step went non-finite: the likely cause, read from the batch and the terms.

The NaN guard of the training loop stops on a non-finite loss term; :func:`likely_cause`
turns what it saw into advice, checked in this order:

1. the batch itself holds non-finite or absurd grasps (broken data, not the optimiser);
2. category ids the model's ``n_classes`` cannot hold (the class term's cross-entropy);
3. only the class term is non-finite (the category head or its targets);
4. otherwise the optimisation diverged (learning rate, missing gradient clipping).
"""

from __future__ import annotations

import numpy as np

#: A grasp side longer than this many image sides is not a grasp (a unit or parsing error).
MAX_SIDE_IN_IMAGES = 4.0


def _valid_grasps(batch: dict) -> tuple[np.ndarray, np.ndarray]:
    """(M, 5) grasps and (M,) classes of the valid rows of a host batch."""
    grasps = np.asarray(batch["grasps"], np.float64)
    count = np.asarray(batch["count"]).reshape(-1)
    valid = np.asarray(batch.get("valid", np.ones(len(count), bool))).reshape(-1)
    mask = (np.arange(grasps.shape[1])[None, :] < count[:, None]) & valid[:, None]
    return grasps[mask], np.asarray(batch["classes"])[mask]


def likely_cause(bad_terms, batch: dict | None, n_classes: int, optim_cfg=None) -> str:
    """One sentence of advice for a non-finite step (see the module docstring).

    Args:
      bad_terms: names of the non-finite metrics (``loss``, ``box``, ``class``, ...).
      batch: the host batch of that step (``grasps`` (B, G, 5), ``count``, ``classes``,
        ``valid``, ``image``) or None when it is not at hand.
      n_classes: the model's category outputs.
      optim_cfg: the OptimConfig (its ``lr`` and ``clip_norm`` are quoted), optional.
    """
    bad = set(bad_terms)
    if batch is not None:
        grasps, classes = _valid_grasps(batch)
        size = max(np.shape(batch["image"])[1:3]) if "image" in batch else None
        if grasps.size and not np.isfinite(grasps).all():
            return ("the batch holds non-finite grasp values (x, y, w, h or theta): the data "
                    "is broken, not the optimiser; re-run data_prep with --strict to name the "
                    "file")
        if grasps.size and size and (np.abs(grasps[:, 2:4]) > MAX_SIDE_IN_IMAGES * size).any():
            return (f"the batch holds grasps longer than {MAX_SIDE_IN_IMAGES:g} image sides: "
                    "the data's units are wrong (check the label files)")
        if classes.size and (classes.max() >= n_classes or classes.min() < 0):
            return (f"the batch holds category ids {int(classes.min())}..{int(classes.max())} "
                    f"but the model has model.n_classes={n_classes}: set model.n_classes to "
                    "the data's category count (or leave it unset)")
    if bad <= {"class", "loss"} and "class" in bad:
        return (f"only the class term is non-finite: check the data's category ids against "
                f"model.n_classes={n_classes}")
    lr = f" (now {optim_cfg.lr:g})" if optim_cfg is not None else ""
    clip = "" if optim_cfg is None or optim_cfg.clip_norm is None else \
        f" (now {optim_cfg.clip_norm:g})"
    return (f"the data looks sound, so the optimisation diverged: lower optim.lr{lr} or set "
            f"a smaller optim.clip_norm{clip}")
