"""Typed configs: recipes, ``--set`` overrides (coercion, errors), JSON round trip, one
conversion path for both, choice fields, and a package that imports no JAX."""

import dataclasses
import json
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from graspformer_jax import configs as C
from graspformer_jax.configs import DetectorConfig, detector_config


def test_recipes_resolve_model_names():
    for name in C.RECIPES:
        cfg = C.get_recipe(name)
        assert isinstance(cfg.model, DetectorConfig)
        assert cfg.recipe == name
    paper = C.get_recipe("paper")
    assert paper.model == detector_config("swin_t")
    assert paper.data.batch_size == 64
    assert (paper.optim.name, paper.optim.lr, paper.optim.momentum) == ("sgd", 1e-3, 0.99)
    assert (paper.optim.schedule, paper.optim.decay_every_epochs, paper.optim.decay_factor) == (
        "step", 10.0, 0.1)
    assert (paper.objective.box_weight, paper.objective.angle_weight,
            paper.objective.class_weight) == (0.05, 0.25, 0.5)


def test_paper_recipe_is_what_the_paper_states():
    """224 px, 18 offline rotations and no other augmentation; batch 64; SGD momentum 0.99, lr
    1e-3 / 10 every 10 epochs, no warm-up; weights 0.05 / 0.25 / 0.5."""
    paper = C.get_recipe("paper")
    assert (paper.data.image_size, paper.data.rotations, paper.data.augment) == (224, 18, None)
    assert paper.data.batch_size == 64 and paper.loop.microbatches == 1
    optim = paper.optim
    assert (optim.name, optim.momentum, optim.lr, optim.schedule) == ("sgd", 0.99, 1e-3, "step")
    assert (optim.decay_every_epochs, optim.decay_factor, optim.warmup_steps) == (10.0, 0.1, 0)
    assert (optim.weight_decay, optim.clip_norm, optim.nesterov) == (0.0, None, False)
    weights = [paper.objective.weight(t) for t in C.LOSS_TERMS]
    assert weights == [0.05, 0.25, 0.5, 1.0, 0.0]  # box, angle, class; conf 1.0 and size 0 are ours


def test_overrides_are_typed():
    cfg = C.build_config("default", [
        "optim.lr=3e-4",                    # float
        "loop.steps=1_000",                 # int with separator
        "loop.epochs=None",                 # optional -> None
        "data.augment=off",                 # optional section switched off
        "loop.tensorboard=no",              # bool
        "model.encoder.depths=(1, 1, 2, 1)",  # tuple inside a nested dataclass
        "optim.no_decay_patterns=norm,bias",  # variadic tuple of str
        "optim.clip_norm=1",                # int text into float | None
        "init_from=/x/y",
    ])
    assert cfg.optim.lr == 3e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.loop.steps == 1000 and cfg.loop.epochs is None
    assert cfg.data.augment is None
    assert cfg.loop.tensorboard is False
    assert cfg.model.encoder.depths == (1, 1, 2, 1)
    assert cfg.optim.no_decay_patterns == ("norm", "bias")
    assert cfg.optim.clip_norm == 1.0 and isinstance(cfg.optim.clip_norm, float)
    assert cfg.init_from == "/x/y"


def test_model_set_by_name_then_field():
    cfg = C.build_config("default", ["model=swin_cpu", "model.decoder_width=24"])
    assert cfg.model.encoder == detector_config("swin_cpu").encoder
    assert cfg.model.decoder_width == 24


@pytest.mark.parametrize("assignment, needle", [
    ("optim.lrr=1", "did you mean optim.lr"),
    ("nope=1", "valid keys under the top level: recipe, model, data"),
    ("loop.steps=abc", "loop.steps: expected int or None, got 'abc'"),
    ("loop.tensorboard=maybe", "loop.tensorboard: expected bool, got 'maybe'"),
    ("data.augment=maybe", "expected Augment or None"),
    ("model.encoder.depths=1,2", "model.encoder.depths=1,2: SwinConfig: depths (1, 2)"),
    ("model=not_a_model", "unknown model config 'not_a_model'"),
    ("optim.name=bogus", "optim.name: 'bogus' is not one of ('sgd', 'adamw')"),
    ("model.dtype=float64", "model.dtype: 'float64' is not one of"),
    ("loop.microbatches=0",
     "loop.microbatches=0: LoopConfig.microbatches must be in [1, 4096], got 0"),
    ("data=3", "set the fields of this section"),
    ("loop.steps", "must look like key=value"),
    ("loop.seed.x=1", "has no field 'x'"),
    ("loop.seed=None", "loop.seed: expected int, got None"),
])
def test_override_errors_are_clear(assignment, needle):
    with pytest.raises(C.ConfigError) as err:
        C.apply_override(C.get_recipe("default"), assignment)
    assert needle in str(err.value)


def test_optional_section_on_off_and_fields():
    cfg = C.build_config("default", ["data.augment=None"])
    assert cfg.data.augment is None
    with pytest.raises(C.ConfigError, match="set data.augment=default first"):
        C.apply_override(cfg, "data.augment.rotate=10")
    cfg = C.apply_overrides(cfg, ["data.augment=default", "data.augment.rotate=10",
                                  "data.augment.scale=0.8,1.25"])
    assert cfg.data.augment.rotate == 10.0 and cfg.data.augment.scale == (0.8, 1.25)
    assert cfg.data.augment.flip is True  # the other fields keep their defaults
    assert C.config_from_json(C.config_to_json(cfg)) == cfg


def test_unknown_key_lists_valid_keys_of_its_section():
    with pytest.raises(C.ConfigError) as err:
        C.apply_override(C.get_recipe("default"), "loop.keep=3")
    message = str(err.value)
    for key in ("loop.keep_last", "loop.keep_best", "loop.eval_every"):
        assert key in message


def test_json_round_trip_and_atomic_save(tmp_path):
    cfg = C.build_config("paper", ["model.encoder.depths=1,1,1,1", "loop.steps=7",
                                   "optim.clip_norm=None"])
    path = tmp_path / "run" / "config.json"
    C.save_config(cfg, path)
    assert [p.name for p in path.parent.iterdir()] == ["config.json"]  # no temp file left
    data = json.loads(path.read_text())
    assert data["model"]["encoder"]["depths"] == [1, 1, 1, 1]
    back = C.load_config(path)
    assert back == cfg
    assert isinstance(back.model.encoder.depths, tuple)


def test_load_config_rejects_unknown_keys(tmp_path):
    data = C.to_dict(C.get_recipe("default"))
    data["loop"]["bogus"] = 1
    path = tmp_path / "config.json"
    path.write_text(json.dumps(data))
    with pytest.raises(C.ConfigError, match=r"config.json: .*loop\.bogus"):
        C.load_config(path)
    path.write_text("{not json")
    with pytest.raises(C.ConfigError, match="not valid JSON"):
        C.load_config(path)


def test_config_diff_names_changed_keys():
    a = C.get_recipe("default")
    b = C.apply_overrides(a, ["optim.lr=0.5", "model.encoder.depths=1,1,1,1"])
    assert sorted(C.config_diff(a, b)) == ["model.encoder.depths", "optim.lr"]
    assert C.config_diff(a, a) == []


def test_valid_keys_cover_nested_fields():
    keys = C.valid_keys(C.TrainConfig)
    for key in ("model", "model.encoder.embed_dim", "objective.box_weight", "optim.lr",
                "data.batch_size", "loop.keep_last"):
        assert key in keys


def test_unknown_recipe():
    with pytest.raises(C.ConfigError, match="known: default, cornell_sample_cpu, "
                                            "cornell_jacquard_cpu, cornell_full_cpu, paper"):
        C.get_recipe("nope")


def test_cornell_sample_cpu_recipe_follows_docs_objective():
    cfg = C.get_recipe("cornell_sample_cpu")
    assert cfg.model.encoder.window_size == 5 and cfg.model.encoder.embed_dim == 32
    assert (cfg.data.image_size, cfg.data.rotations, cfg.data.batch_size) == (160, 18, 8)
    assert (cfg.data.val_fraction, cfg.data.split, cfg.data.split_seed) == (0.2, "image", 0)
    assert cfg.data.augment.rotate == 10.0 and cfg.data.augment.flip
    assert cfg.objective.box_weight == 0.5 and cfg.objective.angle_weight == 0.25
    assert cfg.objective.clip_box_centre is True and cfg.objective.conf_target == "iou"
    assert (cfg.optim.name, cfg.optim.lr, cfg.optim.schedule, cfg.optim.warmup_steps) == (
        "adamw", 1e-3, "cosine", 100)
    assert cfg.loop.steps == 1800 and cfg.loop.eval_candidates == 20
    # docs/objective.md's command gives this very config: the recipe alone reproduces it.
    sets = ["model.encoder.window_size=5", "data.image_size=160", "data.batch_size=8",
            "data.augment.rotate=10", "objective.box_weight=0.5", "objective.clip_box_centre=true",
            "objective.conf_target=iou",
            "optim.name=adamw", "optim.lr=1e-3", "optim.weight_decay=0.05",
            "optim.schedule=cosine", "optim.warmup_steps=100", "optim.clip_norm=1.0",
            "loop.steps=1800", "loop.eval_every=300", "loop.checkpoint_every=600"]
    assert C.build_config("cornell_sample_cpu", sets) == cfg


def test_cornell_jacquard_cpu_is_the_cpu_recipe_after_jacquard_pretraining():
    """docs/accuracy.md's two commands in one: the pretraining is cornell_sample_cpu on the 38
    Jacquard views with 18 rotations, then cornell_sample_cpu itself."""
    cfg = C.get_recipe("cornell_jacquard_cpu")
    assert cfg == dataclasses.replace(C.get_recipe("cornell_sample_cpu"),
                                      recipe="cornell_jacquard_cpu", pretrain=cfg.pretrain)
    assert cfg.pretrain == C.PretrainConfig(source="../shared/data/jacquard_sample",
                                            extra_train=("../shared/data/jacquard_more",),
                                            extra_rotations=18, steps=None)
    assert C.build_config("cornell_sample_cpu", [
        "pretrain.source=../shared/data/jacquard_sample",
        "pretrain.extra_train=../shared/data/jacquard_more", "pretrain.extra_rotations=18",
        "recipe=cornell_jacquard_cpu"]) == cfg


def test_configs_import_no_jax():
    """The configs are plain Python: a CLI can parse and print them without loading JAX."""
    code = ("import sys, graspformer_jax.configs as C; C.build_config('paper'); "
            "heavy = [m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'optax', "
            "'numpy', 'orbax')]; print(heavy); sys.exit(1 if heavy else 0)")
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(root)}, cwd=root, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr


@pytest.mark.parametrize("text, json_value, tp", [
    ("1,2,3", [1, 2, 3], tuple[int, ...]),
    ("(0.8, 1.25)", [0.8, 1.25], tuple[float, ...]),
    ("norm", ["norm"], tuple[str, ...]),
    ("3", 3.0, float),
    ("1e3", 1000, int),
    ("off", False, bool),
    ("None", None, int | None),
    ("2024", "2024", str | None),
    ("adamw", "adamw", typing.Literal["sgd", "adamw"]),
])
def test_text_and_json_take_one_conversion_path(text, json_value, tp):
    """--set text is read as a literal, then goes through the JSON path: both agree."""
    assert C.value_from_text(text, tp, "k") == C.from_jsonable(json_value, tp, "k")


def test_choice_fields_are_checked_on_creation():
    with pytest.raises(C.ConfigError, match=r"OptimConfig.schedule: 'linear' is not one of"):
        C.OptimConfig(schedule="linear")
    with pytest.raises(C.ConfigError, match=r"DataConfig.split: 'random' is not one of"):
        C.DataConfig(split="random")
    with pytest.raises(C.ConfigError, match=r"model\.dtype: 'half' is not one of"):
        C.config_from_json({"model": {"dtype": "half"}})


def test_new_step_fields_reach_set_list_keys_and_json(tmp_path):
    keys = C.valid_keys(C.TrainConfig)
    for key in ("model.dtype", "loop.microbatches", "loop.fsdp"):
        assert key in keys
    cfg = C.build_config("default", ["model.dtype=bfloat16", "loop.microbatches=4",
                                     "loop.fsdp=2"])
    assert (cfg.model.dtype, cfg.loop.microbatches, cfg.loop.fsdp) == ("bfloat16", 4, 2)
    C.save_config(cfg, tmp_path / "config.json")
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["model"]["dtype"] == "bfloat16"
    assert (saved["loop"]["microbatches"], saved["loop"]["fsdp"]) == (4, 2)
    assert C.load_config(tmp_path / "config.json") == cfg


def test_a_folder_named_by_digits_stays_a_string():
    cfg = C.build_config("default", ["data.shards=2024", "init_from=runs/1,2"])
    assert cfg.data.shards == "2024" and cfg.init_from == "runs/1,2"


# ----------------------------------------------------------------------------- ranges


def test_every_numeric_field_declares_its_range():
    """A numeric field added without a range fails here: each one's range is part of its
    class's definition (``configs.base.ranged``)."""
    from config_probes import numeric_fields

    from graspformer_jax.configs import base

    fields = numeric_fields()
    assert len(fields) > 60 and "model.n_angle_bins" in dict(fields)
    missing = [key for key, f in fields if base.field_range(f) is None]
    assert not missing, f"numeric config fields without a declared range: {missing}"


def test_each_probe_is_one_error_line_naming_the_key_or_accepted():
    """0, -1, NaN and 1e12 in every numeric field, through ``train --set``: refused with one
    ``error:`` line that names the key (exit 2), or accepted (tests/test_train_cli.py then
    trains with every accepted value). Never a traceback."""
    from config_probes import PROBES, numeric_fields, probe

    bad = []
    accepted = set()
    for key, _ in numeric_fields():
        for text in PROBES:
            code, err = probe(key, text)
            if code == 0:
                accepted.add((key, text))
                continue
            lines = err.strip().splitlines()
            if not (code == 2 and len(lines) == 1 and lines[0].startswith("error: ")
                    and key in lines[0]):
                bad.append(f"{key}={text}: exit {code}, {err!r}")
    assert not bad, "\n".join(bad)
    for key in ("model.n_angle_bins", "model.encoder.window_size", "data.image_size",
                "data.batch_size", "optim.lr", "loop.eval_candidates"):
        assert not any((key, text) in accepted for text in PROBES), key
    assert not any(text in ("nan", "1e12") for _, text in accepted), sorted(accepted)


def test_a_saved_config_out_of_range_names_its_key(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"model": {"n_angle_bins": 0}}))
    with pytest.raises(C.ConfigError, match=r"model\.n_angle_bins"):
        C.load_config(path)
