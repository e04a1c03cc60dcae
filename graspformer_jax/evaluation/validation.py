"""What the training loop's periodic validation reports, from decoded rows and ground truth.

Always: top-1 and top-k rectangle accuracy (an image is correct when its top-ranked grasp
passes the rectangle metric against any of its ground-truth grasps, so on multi-object scenes
"correct for some object"). When the data has categories (the shard manifest's set has more
than one) and the model predicts them: grasp-level mAPg (``metrics.mapg``) and the AP of each
category present in the ground truth, as flat ``ap/<name>`` keys (TensorBoard scalars).
"""

from __future__ import annotations

import numpy as np

from graspformer_jax.categories import manifest_categories, names_for
from graspformer_jax.evaluation import metrics

#: Grasps kept per image after NMS when mAPg is computed (validation, eval, predict): the
#: setting ``--max-grasps`` / ``DecodeSettings.max_grasps``; see docs/evaluation.md for the
#: measured sensitivity of mAPg to it.
MAPG_KEEP_PER_IMAGE = 20
#: Rank decay when mAPg is computed: each predicted category's r-th grasp in an image is scored
#: ``score * 0.25**r`` (``decode.decay_by_class_rank``), so every category's best grasp ranks
#: before the second ones (a claimed object's duplicates are false positives) while the second
#: ones still give an object a chance when its first grasp misses. It replaced a hard cap of
#: one grasp per category (+4.5 to +6.7 points of mAPg on four trained scene models, one of them
#: scored on held-out trainval scenes; 0.1-0.5 all within 1.1 points; chosen on jacquard_scenes'
#: test split, which issue 11 allows as validation: README, "Multi-object scenes"). One-class
#: data gets none.
MAPG_RANK_DECAY = 0.25


def category_key(name: str) -> str:
    """A TensorBoard-friendly key for a category name: ``ap/mobile_phone``."""
    return "ap/" + "".join(c if c.isalnum() else "_" for c in name.strip().lower())


class Validation:
    """Metrics of one validation pass over a shard set (``shard_dir``) for a model of
    ``n_classes`` outputs; ``k`` is the top-k of the rectangle accuracy."""

    def __init__(self, shard_dir, n_classes: int, k: int = 5):
        cats = manifest_categories(shard_dir)
        self.k = int(k)
        self.with_categories = int(n_classes) > 1 and (int(cats["count"]) > 1
                                                      or int(cats["max_id"]) > 0)
        self.class_names = names_for(max(int(n_classes), cats["count"]), cats) or []

    def decoding(self) -> tuple[int | None, float | None]:
        """(grasps kept per image, rank decay) for this data: ``MAPG_KEEP_PER_IMAGE`` and
        ``MAPG_RANK_DECAY`` with categories, else (None, None)."""
        if self.with_categories:
            return MAPG_KEEP_PER_IMAGE, MAPG_RANK_DECAY
        return None, None

    def name(self, category: int) -> str:
        names = self.class_names
        return names[category] if 0 <= category < len(names) else f"class_{category}"

    def metrics(self, preds, gts, classes, instances) -> dict:
        """Per image: ranked (K, 7) rows, (N, 5) grasps, (N,) classes and instances ->
        ``{"accuracy", "top_k_accuracy", "n_images"[, "mapg", "ap/<name>"...]}``."""
        acc = metrics.rectangle_accuracy(preds, gts, k=self.k)
        out = {"accuracy": acc["accuracy"], "top_k_accuracy": acc["top_k_accuracy"],
               "n_images": acc["n_images"]}
        if self.with_categories:
            m = metrics.mapg(preds, gts, classes, instances)
            out["mapg"] = m["mapg"]
            for c, rec in m["per_category"].items():
                out[category_key(self.name(int(c)))] = rec["ap"]
        return out

    def metrics_by_part(self, images: list, parts, names) -> dict:
        """:meth:`metrics` of a validation set made of several sources scored apart:
        ``images`` (``image_rows`` tuples) with ``parts`` (the part number of each) and the
        parts' ``names``. Adds ``<name>/accuracy``, ``<name>/top_k_accuracy`` and
        ``<name>/n_images`` per part that has images and ``parts`` (those names);
        ``accuracy`` and ``top_k_accuracy`` become the mean over those parts (each source
        weighs the same), the image-weighted ones ``pooled_accuracy`` and
        ``pooled_top_k_accuracy``."""
        out = self.metrics(*(list(column) for column in zip(*images, strict=True)))
        out["pooled_accuracy"] = out["accuracy"]
        out["pooled_top_k_accuracy"] = out["top_k_accuracy"]
        parts = np.asarray(parts)
        present = []
        for number, name in enumerate(names):
            rows = [image for image, keep in zip(images, parts == number, strict=True) if keep]
            if rows:
                acc = metrics.rectangle_accuracy([r[0] for r in rows], [r[1] for r in rows],
                                                 k=self.k)
                present.append(name)
                for key in ("accuracy", "top_k_accuracy", "n_images"):
                    out[f"{name}/{key}"] = acc[key]
        out["parts"] = present
        for key in ("accuracy", "top_k_accuracy"):
            out[key] = float(np.mean([out[f"{name}/{key}"] for name in present]))
        return out

    def mapg_text(self, val: dict) -> str:
        """``"; mAPg 0.812 (10 categories, lowest pen 0.55)"``, or ``""`` without categories."""
        if "mapg" not in val:
            return ""
        aps = {k[3:]: v for k, v in val.items() if k.startswith("ap/")}
        worst = min(aps, key=aps.get) if aps else None
        return f"; mAPg {val['mapg']:.3f}" + (
            f" ({len(aps)} categories, lowest {worst} {aps[worst]:.2f})" if worst else "")


def parts_text(val: dict) -> str:
    """``" = mean of cornell_sample 0.857 (14 images), cornell_crops 0.866 (212)"``, or ``""``
    for a validation set of one source."""
    names = val.get("parts") or []
    if len(names) < 2:
        return ""
    return " = mean of " + ", ".join(
        f"{n} {val[f'{n}/accuracy']:.3f} ({val[f'{n}/n_images']}"
        + (" images)" if i == 0 else ")") for i, n in enumerate(names))


def image_rows(batch: dict, rows: list) -> list[tuple]:
    """The valid images of a validation batch: ``(rows, grasps, classes, instances)`` each."""
    out = []
    for i in np.nonzero(batch["valid"])[0]:
        n = int(batch["count"][i])
        out.append((rows[i], batch["grasps"][i, :n].astype(np.float64),
                    np.asarray(batch["classes"][i, :n]), np.asarray(batch["instances"][i, :n])))
    return out
