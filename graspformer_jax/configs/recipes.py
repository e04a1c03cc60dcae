"""Named training recipes, one small function each (``--recipe NAME``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable

from graspformer_jax.configs.data import Augment, DataConfig
from graspformer_jax.configs.model import detector_config, swin_config
from graspformer_jax.configs.objective import ObjectiveConfig
from graspformer_jax.configs.optim import OptimConfig
from graspformer_jax.configs.parse import apply_overrides
from graspformer_jax.configs.train import LoopConfig, PretrainConfig, TrainConfig
from graspformer_jax.errors import ConfigError


def default() -> TrainConfig:
    """The no-argument run: the embedded 20-image Cornell sample (16 train / 4 val images, each
    training image rotated 18 times), the small ``swin_cpu`` model at 96x96, AdamW with warm-up
    and cosine decay; a few minutes on a 2-core CPU, compile included."""
    return TrainConfig(
        recipe="default",
        model=detector_config("swin_cpu"),
        data=DataConfig(image_size=96, rotations=18, batch_size=8, eval_batch_size=4,
                        val_fraction=0.2),
        optim=OptimConfig(name="adamw", lr=2e-3, weight_decay=0.05, schedule="cosine",
                          warmup_steps=30, clip_norm=1.0),
        loop=LoopConfig(epochs=8, log_every=12, keep_last=2),
    )


def cornell_sample_cpu() -> TrainConfig:
    """The learning recipe on the 70-image Cornell sample (56 train / 14 val images, image-wise
    split), <= 60 minutes on 2 CPU cores. Values and their reasons: docs/objective.md,
    "cornell_sample_cpu recipe" (swin_cpu with window 5 at 160 px, box weight 0.5 with the
    box-centre clip, IoU-aware confidence target, AdamW with warm-up and cosine decay, 1800 steps
    of batch 8, online +-10 deg rotation). Its accuracy on unseen objects: docs/accuracy.md
    (``experiments.cv``)."""
    return TrainConfig(
        recipe="cornell_sample_cpu",
        model=detector_config("swin_cpu", encoder=swin_config("swin_cpu", window_size=5)),
        data=DataConfig(source="../shared/data/cornell_sample", image_size=160, rotations=18,
                        batch_size=8, eval_batch_size=7, val_fraction=0.2, split="image",
                        split_seed=0, augment=Augment(rotate=10.0)),
        objective=ObjectiveConfig(box_weight=0.5, clip_box_centre=True, conf_target="iou"),
        optim=OptimConfig(name="adamw", lr=1e-3, weight_decay=0.05, schedule="cosine",
                          warmup_steps=100, clip_norm=1.0, final_lr_ratio=0.0),
        loop=LoopConfig(epochs=None, steps=1800, log_every=50, eval_every=300,
                        checkpoint_every=600, keep_last=2, seed=0, eval_candidates=20),
    )


def cornell_jacquard_cpu() -> TrainConfig:
    """``cornell_sample_cpu`` whose encoder is first pretrained on the 38 Jacquard views of
    ``../shared/data/jacquard_sample`` and ``jacquard_more`` (18 rotations each; otherwise the
    same settings and 1,800 steps), in ``<workdir>/pretrain``: one command trains both, about
    18 + 14 min on 2 CPU cores (a cross-validation pretrains once for all folds). Its
    cross-validated accuracy against ``cornell_sample_cpu``: docs/accuracy.md."""
    return dataclasses.replace(
        cornell_sample_cpu(), recipe="cornell_jacquard_cpu",
        pretrain=PretrainConfig(source="../shared/data/jacquard_sample",
                                extra_train=("../shared/data/jacquard_more",),
                                extra_rotations=18))


def cornell_full_cpu() -> TrainConfig:
    """Every real Cornell scene at hand: the 70 frames of ``../shared/data/cornell_sample``
    and the 1,056 crops of 528 further scenes in ``../shared/data/cornell_crops``, split by
    blocks of consecutive scene ids with the last 15 % of each source's scenes set apart as a
    test set (``data.test_fraction``); the raw frames visited ``data.repeats`` times as often
    as the crops; 4,000 steps (about 20 minutes on 2 CPU cores; 2,000 scored lower in the
    block cross-validation); otherwise ``cornell_sample_cpu``. Its cross-validated accuracy,
    raw frames and crops apart, and the shipped model's on the test block: docs/accuracy.md."""
    base = cornell_sample_cpu()
    return dataclasses.replace(
        base, recipe="cornell_full_cpu",
        data=dataclasses.replace(base.data, more_sources=("../shared/data/cornell_crops",),
                                 split="block", test_fraction=0.15, repeats=(6, 1)),
        loop=dataclasses.replace(base.loop, steps=4000, eval_every=1000, checkpoint_every=1000))


def paper() -> TrainConfig:
    """Exactly what the paper states: images scaled to 224 x 224, 18 offline rotations by 20
    degrees and no other augmentation, batch 64, SGD with momentum 0.99, lr 1e-3 divided by 10
    every 10 epochs, loss weights 0.05 (CIoU) / 0.25 (angle) / 0.5 (class). What the paper
    leaves open is ours and listed in the README's deviations table: the Swin-T variant, the
    confidence weight 1.0, 30 epochs, no warm-up, no weight decay, no gradient clipping, the
    label-free crop before the scaling, a 20 % image-wise validation split."""
    return TrainConfig(
        recipe="paper",
        model=detector_config("swin_t"),
        data=DataConfig(image_size=224, rotations=18, augment=None, batch_size=64,
                        eval_batch_size=32),
        objective=ObjectiveConfig(box_weight=0.05, angle_weight=0.25, class_weight=0.5,
                                  conf_weight=1.0),
        optim=OptimConfig(name="sgd", lr=1e-3, momentum=0.99, weight_decay=0.0,
                          schedule="step", decay_every_epochs=10.0, decay_factor=0.1,
                          warmup_steps=0, clip_norm=None),
        loop=LoopConfig(epochs=30, log_every=20, keep_last=3),
    )


def vmrd() -> TrainConfig:
    """The paper's VMRD setting, as ``paper`` (Swin-T at 224 px, batch 64, SGD momentum 0.99,
    lr 1e-3 / 10 every 10 epochs, loss weights 0.05 / 0.25 / 0.5) with VMRD's 31 categories and
    its official trainval / test split. Data: ``--data`` shards from ``data_prep.vmrd``, or
    ``data.source`` a VMRD folder (default ``data/VMRD``, prepared on first use)."""
    cfg = paper()
    return dataclasses.replace(
        cfg, recipe="vmrd", model=dataclasses.replace(cfg.model, n_classes=31),
        data=dataclasses.replace(cfg.data, source="data/VMRD", split="official"))


def jacquard_scenes_cpu() -> TrainConfig:
    """Multi-object scenes on a 2-core CPU in <= 60 minutes: ``../shared/data/jacquard_scenes``
    (240 trainval / 60 test scenes, official split; 10 of VMRD's 31 categories), prepared on
    first use at 224 px with 6 offline rotations and online +-30 deg rotation; ``swin_cpu``;
    the Cornell CPU recipe's objective (box weight 0.5, box-centre clip) with angle weight 1.0
    (the thin scene grasps fail on the angle first), AdamW with cosine decay, 4000 steps of
    batch 8. ``model.n_classes`` comes from the shard manifest (31). Values and measurements:
    README, "Multi-object scenes (VMRD layout)"."""
    return TrainConfig(
        recipe="jacquard_scenes_cpu",
        model=detector_config("swin_cpu"),
        data=DataConfig(source="../shared/data/jacquard_scenes", image_size=224, rotations=6,
                        batch_size=8, eval_batch_size=8, split="official",
                        augment=Augment(rotate=30.0)),
        objective=ObjectiveConfig(box_weight=0.5, angle_weight=1.0, clip_box_centre=True),
        optim=OptimConfig(name="adamw", lr=1e-3, weight_decay=0.05, schedule="cosine",
                          warmup_steps=100, clip_norm=1.0, final_lr_ratio=0.0),
        loop=LoopConfig(epochs=None, steps=4000, log_every=50, eval_every=500,
                        checkpoint_every=1000, keep_last=2, seed=0, eval_candidates=100),
    )


RECIPES: dict[str, Callable[[], TrainConfig]] = {
    "default": default,
    "cornell_sample_cpu": cornell_sample_cpu,
    "cornell_jacquard_cpu": cornell_jacquard_cpu,
    "cornell_full_cpu": cornell_full_cpu,
    "paper": paper,
    "vmrd": vmrd,
    "jacquard_scenes_cpu": jacquard_scenes_cpu,
}


def get_recipe(name: str) -> TrainConfig:
    if name not in RECIPES:
        raise ConfigError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")
    return RECIPES[name]()


def build_config(recipe: str = "default", overrides: Iterable[str] = ()) -> TrainConfig:
    """A named recipe with ``key=value`` overrides applied in order."""
    return apply_overrides(get_recipe(recipe), overrides)
