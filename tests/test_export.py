"""The exported inference function reproduces the live model; the bundle's files are complete."""

import json
import re

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import serialization

from graspformer_jax import configs as config_lib
from graspformer_jax import inference
from graspformer_jax.inference import export as export_lib
from graspformer_jax.inference import predictor
from graspformer_jax.inference.export import export_bundle
from graspformer_jax.inference.live import device_function
from graspformer_jax.training.rundir import CONFIG_FILE

SIZE = 64
ORIGIN = {"step": 7, "which": "latest", "params": "ema", "checkpoint": "run/checkpoints/7"}
TRAIN_DATA = {"source_ids": ["cornell/01/pcd0100", "cornell/01/pcd0101"],
              "source_sizes": {"640x480": 2}}


@pytest.fixture(scope="module")
def run(tmp_path_factory, random_params):
    cfg = config_lib.TrainConfig(data=config_lib.DataConfig(image_size=SIZE))
    params = random_params(cfg.model, SIZE)
    out = tmp_path_factory.mktemp("export") / "bundle"
    # The built-in check against the live model (verify=True) is asserted in the end-to-end
    # test; here the comparison is done once, below, at a batch size the export never saw.
    meta = export_bundle(cfg, params, out, top_k=30, crop=(10, 0, 100), origin=ORIGIN,
                         train_data=TRAIN_DATA, verify=False)
    return cfg, params, out, meta


def test_export_reproduces_the_live_model(run):
    cfg, params, out, meta = run
    bundle = inference.load(out)
    # Batch 3, never traced at export time: the batch dimension is symbolic.
    assert meta["symbolic_batch"] and bundle.batch is None
    images = np.random.default_rng(1).integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)
    got = bundle.run_batch(images)
    want = jax.jit(device_function(cfg.model, top_k=30))(params, images)
    assert got["grasps"].shape == (3, 30, 5) and got["heatmap"].shape == (3, 8, 8)
    for key in ("grasps", "classes", "scores", "heatmap"):
        np.testing.assert_allclose(got[key], np.asarray(want[key]), rtol=1e-6, atol=1e-6)
    # Different images give different outputs (the comparison above is not vacuous).
    assert not np.allclose(got["scores"][0], got["scores"][1])


def test_bundle_files(run):
    cfg, params, out, meta = run
    on_disk = json.loads((out / predictor.BUNDLE_JSON).read_text())
    assert on_disk == json.loads(json.dumps(meta))
    assert on_disk["image_size"] == SIZE and on_disk["crop"] == [10, 0, 100]
    assert on_disk["step"] == 7 and "cpu" in on_disk["platforms"]
    assert on_disk["origin"] == ORIGIN and on_disk["train_data"] == TRAIN_DATA
    loaded = inference.load(out)
    assert loaded.origin == ORIGIN and loaded.train_data == TRAIN_DATA
    assert predictor.describe_origin(loaded.origin) == "step 7 (latest, EMA parameters)"
    assert on_disk["verification"] is None
    assert config_lib.load_config(out / CONFIG_FILE) == cfg
    portable = serialization.msgpack_restore((out / predictor.PARAMS_FILE).read_bytes())
    restored = ocp.StandardCheckpointer().restore(
        out / predictor.ORBAX_DIR, jax.tree.map(ocp.utils.to_shape_dtype_struct, params))
    for tree in (portable, restored):
        jax.tree.map(np.testing.assert_array_equal, tree, params)
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_existing_output_is_not_replaced_silently(run):
    cfg, params, out, _ = run
    with pytest.raises(inference.InferenceError, match="exists"):
        export_bundle(cfg, params, out)


def fake_run(tmp_path, random_params):
    """``(config, run folder)``: a step-3 checkpoint of random tiny parameters."""
    import optax

    from graspformer_jax.training import checkpoints as ck
    from graspformer_jax.training.state import TrainState

    cfg = config_lib.build_config("cornell_sample_cpu", ["model=swin_test", "data.image_size=64",
                                                          "data.val_fraction=0"])
    params = random_params(cfg.model, SIZE)
    state = TrainState(step=np.array(3, np.int32), params=params,
                       opt_state=optax.sgd(0.1).init(params))
    work = tmp_path / "run"
    ckpt = ck.Checkpointer(work / "checkpoints", async_save=False)
    ckpt.save(3, state, iterator_state={}, val_accuracy=None,
              meta={"config": config_lib.to_dict(cfg), "train_data": TRAIN_DATA})
    ckpt.close()
    return cfg, work


def test_export_name_writes_a_shipped_bundle_with_its_record(tmp_path, random_params):
    """--name: the bundle without the orbax copy, and record.json with the recipe, the
    checkpoint's training ids, a training command that rebuilds its config, the export
    command, the accuracy given and the input size; inference.load attaches the record."""
    from experiments import export as export_cli
    from graspformer_jax.inference import shipped

    cfg, work = fake_run(tmp_path, random_params)
    out = tmp_path / "demo"
    argv = ["--checkpoint", str(work), "--name", "demo", "--out", str(out), "--accuracy",
            "3/4 top-1", "--accuracy-source", "docs/x.md", "--fixed-batch",
            "--train-commit", "1234abc", "--format", "jax"]  # the graph: tests/test_onnx.py
    assert export_cli.main(argv) == 0
    assert not (out / predictor.ORBAX_DIR).exists()
    meta = json.loads((out / predictor.BUNDLE_JSON).read_text())
    assert meta["params_orbax"] is None and meta["decode"]["max_grasps"] == 20
    record = shipped.read_record(out)
    assert record["name"] == "demo" and record["recipe"] == "cornell_sample_cpu"
    assert record["training_data"]["source_ids"] == TRAIN_DATA["source_ids"]
    assert record["training_data"]["n_images"] == 2 and record["image_size"] == SIZE
    assert record["accuracy"] == {"text": "3/4 top-1", "source": "docs/x.md"}
    assert record["categories"] is None and record["reproduce"]["checkpoint"]["step"] == 3
    assert record["reproduce"]["commit"] == "1234abc"  # the training tree, not the exporting one
    assert record["reproduce"]["export_commit"] == export_lib.repo_commit()
    # the command that exports it again: the run named as its training command writes it
    # (runs/<folder>), without --out (a shipped model's home is the package)
    again = ["--checkpoint", "runs/run", *argv[2:4], *argv[6:]]
    assert record["reproduce"]["export"] == "python -m experiments.export " + " ".join(
        a if " " not in a else f"'{a}'" for a in again)
    assert record["reproduce"]["run"] == "runs/run"
    words = record["reproduce"]["train"].split()
    assert words[:5] == ["python", "-m", "experiments.train", "--recipe", "cornell_sample_cpu"]
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    assert "data.val_fraction=0.0" in sets
    assert config_lib.build_config("cornell_sample_cpu", sets) == cfg  # it rebuilds the run
    loaded = inference.load(out, precompile=False)
    assert loaded.record == record and loaded.settings.max_grasps == 20


def test_held_out_reports_go_into_the_record_and_bad_ones_are_refused(tmp_path, random_params,
                                                                       capsys):
    from experiments import export as export_cli
    from graspformer_jax.inference import shipped

    _, work = fake_run(tmp_path, random_params)
    report = {"data": "../shared/data/cornell_crops", "n_images": 160, "accuracy": 0.9,
              "top_k_accuracy": 1.0, "k": 5, "per_image": [],
              "command": "python -m experiments.eval --data x --exclude-train --tta flip",
              "tta": "flip", "train_overlap": {"n_images": 3, "excluded": True}}
    good, leaky, other = tmp_path / "good.json", tmp_path / "leaky.json", tmp_path / "x.json"
    good.write_text(json.dumps(report))
    leaky.write_text(json.dumps({**report, "train_overlap": {"n_images": 3, "excluded": False}}))
    other.write_text("{}")
    base = ["--checkpoint", str(work), "--name", "demo", "--format", "jax", "--fixed-batch"]
    assert export_cli.main([*base, "--out", str(tmp_path / "a"), "--held-out", str(good)]) == 0
    (entry,) = shipped.read_record(tmp_path / "a")["accuracy"]["held_out"]
    assert entry == {k: report[k] for k in ("data", "command", "n_images", "accuracy",
                                            "top_k_accuracy", "k", "tta")}
    for bad, why in ((leaky, "3 of its images trained the model"), (other, "not an "),
                     (tmp_path / "none.json", "cannot read")):
        capsys.readouterr()
        assert export_cli.main([*base, "--out", str(tmp_path / "b"), "--held-out",
                                str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(bad) in err[0] and why in err[0]


# ----------------------------------------------------------------------------- portable records

_ABSOLUTE = re.compile(r"(?:^|[\s'\"=(,:])(/[A-Za-z0-9_.-]+(?:/[^\s'\"]*)?)")


def absolute_paths(value) -> list[str]:
    """Every absolute path in the strings of a JSON value (whole values and words inside
    command lines)."""
    if isinstance(value, dict):
        return [p for v in value.values() for p in absolute_paths(v)]
    if isinstance(value, list):
        return [p for v in value for p in absolute_paths(v)]
    return _ABSOLUTE.findall(value) if isinstance(value, str) else []


def shipped_files(folder):
    return {name: json.loads((folder / name).read_text())
            for name in ("record.json", predictor.BUNDLE_JSON, CONFIG_FILE)}


@pytest.mark.parametrize("name", ["cornell", "scenes"])
def test_shipped_models_hold_no_absolute_paths_and_say_their_limits(name):
    from graspformer_jax.inference import shipped

    files = shipped_files(shipped.MODELS_DIR / name)
    for file, body in files.items():
        assert not absolute_paths(body), f"{name}/{file}: {absolute_paths(body)}"
    record = files["record.json"]
    assert record["limits"] and record["limits"] in shipped.describe(record)
    if name == "scenes":
        assert "composite scenes of ten Jacquard objects" in record["limits"]
        assert "do not carry over to real photos" in record["limits"]
        assert "vmrd_sample" in record["limits"]


def test_a_shipped_export_writes_no_path_of_this_machine_and_its_limits(tmp_path,
                                                                       random_params):
    """A run in an absolute folder outside the working directory, exported with --name: its
    record, bundle.json and config.json name the run by the folder the reproducing train
    command writes (runs/<run>), and the record carries --limits (or, without it, a sentence
    saying what the model saw and that the rest is untested)."""
    import optax

    from experiments import export as export_cli
    from graspformer_jax.inference import shipped
    from graspformer_jax.training import checkpoints as ck
    from graspformer_jax.training.state import TrainState

    work = tmp_path / "machine" / "ship" / "demo_run"
    cfg = config_lib.build_config("default", ["model=swin_test", "data.image_size=64",
                                              f"init_from={work / 'pretrain'}"])
    params = random_params(cfg.model, SIZE)
    state = TrainState(step=np.array(3, np.int32), params=params,
                       opt_state=optax.sgd(0.1).init(params))
    ckpt = ck.Checkpointer(work / "checkpoints", async_save=False)
    ckpt.save(3, state, iterator_state={}, val_accuracy=None,
              meta={"config": config_lib.to_dict(cfg), "train_data": TRAIN_DATA})
    ckpt.close()
    out = tmp_path / "demo"
    assert export_cli.main(["--checkpoint", str(work), "--name", "demo", "--out", str(out),
                            "--fixed-batch", "--limits", "one object at a time"]) == 0
    files = shipped_files(out)
    for file, body in files.items():
        assert not absolute_paths(body), f"{file}: {absolute_paths(body)}"
    record, meta = files["record.json"], files[predictor.BUNDLE_JSON]
    assert record["limits"] == "one object at a time"
    assert meta["origin"]["checkpoint"] == "runs/demo_run/checkpoints/3"
    assert "--checkpoint runs/demo_run" in record["reproduce"]["export"]
    assert "--workdir runs/demo_run" in record["reproduce"]["train"]
    assert files[CONFIG_FILE]["init_from"] == "runs/demo_run/pretrain"
    assert "limits: one object at a time" in shipped.describe(record)
    default = export_lib.shipped_record("demo", cfg, TRAIN_DATA, None)
    assert default["limits"].startswith("saw only 2 images of the embedded Cornell sample")


def test_the_training_data_description_names_every_source_of_the_run():
    """A run over several sources (``data.more_sources``) says so in its record, with the
    images counted over all of them; a single-source run names its one folder."""
    one = config_lib.TrainConfig(data=config_lib.DataConfig(source="a/cornell"))
    assert export_lib.describe_training_data(one, TRAIN_DATA) == "2 images of a/cornell"
    both = config_lib.TrainConfig(data=config_lib.DataConfig(source="a/cornell",
                                                             more_sources=("b/crops",)))
    assert (export_lib.describe_training_data(both, TRAIN_DATA)
            == "2 images of a/cornell and b/crops")
