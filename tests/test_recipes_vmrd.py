"""The multi-object recipes: ``vmrd`` is the paper's setting with VMRD's categories and split;
``jacquard_scenes_cpu`` reaches the scene set and leaves n_classes to the manifest."""

import dataclasses

from graspformer_jax import configs as C


def test_vmrd_is_the_paper_setting_with_31_categories():
    vmrd, paper = C.get_recipe("vmrd"), C.get_recipe("paper")
    assert vmrd.model.n_classes == 31 and vmrd.data.image_size == 224
    assert vmrd.data.split == "official"
    assert vmrd.objective == paper.objective and vmrd.optim == paper.optim
    assert (vmrd.objective.box_weight, vmrd.objective.angle_weight,
            vmrd.objective.class_weight) == (0.05, 0.25, 0.5)
    assert (vmrd.optim.name, vmrd.optim.momentum, vmrd.optim.lr) == ("sgd", 0.99, 1e-3)
    assert vmrd.data.batch_size == 64 and vmrd.model.encoder == paper.model.encoder
    same = dataclasses.replace(vmrd, recipe="paper", model=paper.model,
                               data=dataclasses.replace(vmrd.data, source=None, split="image"))
    assert C.config_diff(same, paper) == []


def test_jacquard_scenes_cpu_recipe():
    cfg = C.get_recipe("jacquard_scenes_cpu")
    assert cfg.data.source == "../shared/data/jacquard_scenes" and cfg.data.shards is None
    assert cfg.data.split == "official" and cfg.data.image_size == 224
    assert cfg.model.n_classes == 1  # unset: the trainer takes 31 from the manifest
    assert cfg.model.encoder.window_size == 7  # 224 px: token maps 56, 28, 14, 7
