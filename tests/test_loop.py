"""The training loop: SIGKILL + --resume reproduces an uninterrupted run bit for bit, the NaN
guard stops with a clear message and keeps the last good checkpoint, misuse of a workdir gives
clear errors, and the step options reached through the config train as they should: bf16
compute (``model.dtype``) and gradient accumulation (``loop.microbatches``). Tiny model
(swin_test) on 64x64 shards of the embedded Cornell sample.

Tolerances of the option runs (4 SGD steps from the same start, drop-path off so that the
batches see the same network): micro-batches are the same update up to float rounding, measured
1.5e-7 relative on the losses and 1.5e-8 absolute on the parameters; the test allows 1e-5 and
1e-6. bf16 keeps 8 significant bits: measured 0.09 % relative on the losses after 4 steps and
4e-4 absolute on the parameters; the test allows 1 % on the losses."""

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny import TINY, TINY_QUIET, as_set_args

from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.shards import ShardError
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.models.import_weights import WeightImportError
from graspformer_jax.training import checkpoints as ck
from graspformer_jax.training import init_from, loop
from graspformer_jax.training.logging import read_jsonl
from graspformer_jax.training.state import TrainState, init_params
from graspformer_jax.training.step import make_loss_fn

REPO = Path(__file__).resolve().parents[1]
# A run that stops for ever after step ARGV[2] (the test kills it), started as a script.
HANG_AFTER = textwrap.dedent("""
    import sys, time
    from graspformer_jax import configs as C
    from graspformer_jax.training import loop

    def hang(step):
        if step == int(sys.argv[2]):
            while True:
                time.sleep(1)

    cfg = C.build_config("default", sys.argv[3:])
    loop.train(cfg, sys.argv[1], hooks=loop.TrainHooks(after_step=hang))
""")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    prepare_cornell(EMBEDDED_CORNELL, out, size=64, rotations=1, val_fraction=0.2, seed=0,
                    progress=False)
    return out


ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}


def _train_cli(workdir, shards, *extra):
    cmd = [sys.executable, "-m", "experiments.train", "--workdir", str(workdir),
           "--data", str(shards)]
    cmd += as_set_args(TINY)
    cmd += list(extra)
    return subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=600)


def _records(workdir, kind):
    return [r for r in read_jsonl(Path(workdir) / "metrics.jsonl") if r["kind"] == kind]


def _wait_for(predicate, proc, timeout=400.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        if proc.poll() is not None:
            raise AssertionError(f"training exited early ({proc.returncode}):\n"
                                 f"{proc.stdout.read()}")
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("timed out waiting for the training subprocess")


def test_sigkill_then_resume_reproduces_uninterrupted_losses(tmp_path, shards):
    # The uninterrupted run in this process (the same program as the subprocesses', whose
    # compile the session's cache shares); the killed one and its resume are processes.
    cfg = C.build_config("default", [*TINY, f"data.shards={shards}"])
    assert loop.train(cfg, tmp_path / "full", log=lambda text: None).steps == 10

    # Killed after step 6: the checkpoint of step 4 has landed, step 8's has not.
    work = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", HANG_AFTER, str(work), "6", *TINY,
                             f"data.shards={shards}"], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for(lambda: (work / "checkpoints" / "4").is_dir()
                  and any(r["step"] == 6 for r in _records(work, "train")), proc)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (work / "checkpoints" / "8").exists()
    assert not (work / "result.json").exists()

    resumed = _train_cli(work, shards, "--resume")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resume: step 4 from" in resumed.stdout

    a, b = _records(tmp_path / "full", "train"), _records(work, "train")
    assert [r["step"] for r in b] == list(range(1, 11))  # steps 5, 6 rewritten, no duplicates
    terms = ("loss", "box", "angle", "class", "conf", "grad_norm")
    for ra, rb in zip(a, b, strict=True):
        assert {k: ra[k] for k in terms} == {k: rb[k] for k in terms}, ra["step"]
    va, vb = _records(tmp_path / "full", "val"), _records(work, "val")
    assert [(r["step"], r["accuracy"]) for r in va] == [(r["step"], r["accuracy"]) for r in vb]

    _, pa = ck.load_for_inference(tmp_path / "full", which="latest")
    _, pb = ck.load_for_inference(work, which="latest")
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    result = json.loads((work / "result.json").read_text())
    assert result["steps"] == 10 and result["checkpoint"].endswith("checkpoints/10")
    # Both starts recorded (the resume appended), one machine: the CPU /proc/cpuinfo names.
    starts = json.loads((work / "machines.json").read_text())
    assert [s["resumed"] for s in starts] == [False, True]
    [machine] = result["machines"]
    assert "started" not in machine and machine["cpu_count"] == os.cpu_count()
    with open("/proc/cpuinfo") as f:
        model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    assert machine["cpu"]["model"] == model
    assert machine["libraries"]["jax"] == jax.__version__


def test_nan_guard_stops_and_keeps_last_good_checkpoint(tmp_path, shards):
    """Infinite grasp sizes in the batch of step 6 (a hook: same shapes, no new compile)."""
    def poison(step, batch):
        if step != 6:
            return batch
        grasps = batch["grasps"].copy()
        grasps[..., 2:4] = np.inf  # infinite widths and heights: the centres still pick cells
        return {**batch, "grasps": grasps}

    work = tmp_path / "nan"
    cfg = C.build_config("default", [*TINY, f"data.shards={shards}"])
    with pytest.raises(loop.TrainingDiverged) as err:
        loop.train(cfg, work, log=lambda text: None, hooks=loop.TrainHooks(edit_batch=poison))
    message = str(err.value)
    assert err.value.exit_code == 3
    assert "non-finite loss at step 6 (epoch 1): " in message
    assert "loss=nan" in message and "box=nan" in message
    assert f"the last good checkpoint is {work / 'checkpoints' / '4'}" in message
    ckpt = ck.Checkpointer(work / "checkpoints", read_only=True)
    assert ckpt.all_steps() == [4]
    ckpt.close()
    assert not (work / "result.json").exists()
    assert [r["step"] for r in _records(work, "train")] == [1, 2, 3, 4, 5]


def test_workdir_misuse_is_refused(tmp_path, shards):
    cfg = C.build_config("default", [*TINY, f"data.shards={shards}"])
    work = tmp_path / "w"
    C.save_config(cfg, work / "config.json")
    other = C.apply_override(cfg, "optim.lr=0.5")
    with pytest.raises(C.ConfigError, match=r"differs from the run's saved config at optim\.lr"):
        loop.train(other, work, resume=True)
    # Checkpoints of an earlier run and no --resume: refuse instead of mixing two runs.
    earlier = ck.Checkpointer(work / "checkpoints", async_save=False)
    earlier.save(3, TrainState(step=np.int32(3), params={"w": np.zeros(2, np.float32)},
                               opt_state={"m": np.zeros(2, np.float32)}),
                 iterator_state={}, meta={})
    earlier.close()
    with pytest.raises(ck.CheckpointError, match=r"steps \[3\].*pass --resume"):
        loop.train(cfg, work, resume=False)
    with pytest.raises(ShardError, match=r"expected the shard set .*train \(from data_prep\)"):
        loop.train(C.apply_override(cfg, f"data.shards={tmp_path}"), tmp_path / "x")


def test_short_run_then_extend_the_finished_run(tmp_path, shards):
    """A 10-step try of a config that warms up for 30 steps trains (the warm-up cut to 2 steps,
    and said: then its program is TINY's, already compiled); resuming it at another length
    without ``extend`` is refused with the command that continues it; with ``extend`` it goes on
    from its step-10 checkpoint to step 12 and says how the cosine schedule was re-planned."""
    work = tmp_path / "short"
    cfg = C.build_config("default", [*TINY_QUIET, f"data.shards={shards}",
                                     "optim.warmup_steps=30"])
    lines = []
    assert loop.train(cfg, work, log=lines.append).steps == 10
    assert ("warm-up: optim.warmup_steps=30 does not fit a run of 10 steps; warming up for 2 "
            "steps (25% of the run) instead") in lines

    longer = C.apply_override(cfg, "loop.steps=12")
    with pytest.raises(C.ConfigError, match=r"another run length \(loop\.steps\).*add "
                       r"--extend .*--resume --extend --set loop\.steps=N"):
        loop.train(longer, work, resume=True)
    lines.clear()
    result = loop.train(longer, work, resume=True, extend=True, log=lines.append)
    assert result.steps == 12 and result.checkpoint.endswith("checkpoints/12")
    assert any(line.startswith("resume: step 10 from") for line in lines), lines
    [note] = [line for line in lines if line.startswith("extend:")]
    lr = re.search(r"^extend: 10 -> 12 steps; the cosine schedule is re-planned over 12 "
                   r"steps: the learning rate at step 10 goes from (\S+) to (\S+)$", note)
    assert lr and float(lr.group(1)) < float(lr.group(2)), note  # the finished cosine was ~0
    assert [r["step"] for r in _records(work, "train")] == list(range(1, 13))
    assert C.load_config(work / "config.json").loop.steps == 12
    shorter = C.apply_override(cfg, "loop.steps=11")
    with pytest.raises(C.ConfigError, match="the run is at step 12 and would end at step 11"):
        loop.train(shorter, work, resume=True, extend=True, log=lines.append)
    assert C.load_config(work / "config.json").loop.steps == 12  # the refusal changed nothing
    assert json.loads((work / "result.json").read_text())["steps"] == 12


def test_init_from_merges_the_imported_encoder(tmp_path):
    """--init-from: the encoder subtree comes from the imported file, the rest is untouched."""
    from graspformer_jax.models import import_weights

    shapes = ck.abstract_params(C.resolve_model("swin_test"), 64)
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    encoder = jax.tree.map(lambda s: np.full(s.shape, 0.5, s.dtype), shapes["encoder"])
    (tmp_path / "w").mkdir()
    np.savez(tmp_path / "w" / import_weights.ENCODER_FILE, **import_weights.flatten(encoder))
    messages = []
    merged = init_from.params_from(str(tmp_path / "w"), params, messages.append)
    assert all(np.all(np.asarray(x) == 0.5) for x in jax.tree.leaves(merged["encoder"]))
    others = {k: v for k, v in merged.items() if k != "encoder"}
    assert others and all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(others))
    assert messages and f"from {tmp_path / 'w'}" in messages[0]
    with pytest.raises(import_weights.WeightImportError,
                       match="no imported encoder here .* and no training run's checkpoint"):
        init_from.params_from(str(tmp_path), params, messages.append)


# ------------------------------------------------------------------------------------------
# Step options through the loop: model.dtype and loop.microbatches
# ------------------------------------------------------------------------------------------

# SGD with a constant rate and no drop-path: runs that differ only in how a step is computed
# must agree step for step. Batch 4 over micro-batches of 1 image each.
OPTIONS = [
    "model=swin_test", "model.encoder.drop_path_rate=0", "data.image_size=64",
    "data.batch_size=4", "data.eval_batch_size=4", "loop.steps=4", "loop.log_every=1",
    "loop.eval_every=4", "loop.checkpoint_every=4", "loop.eval_candidates=20",
    "loop.tensorboard=false", "optim.name=sgd", "optim.momentum=0.9", "optim.lr=0.01",
    "optim.schedule=constant", "optim.warmup_steps=0",
]
MICRO_LOSS_RTOL, MICRO_PARAM_ATOL = 1e-5, 1e-6
BF16_LOSS_RTOL = 1e-2


@pytest.fixture(scope="module")
def option_runs(tmp_path_factory, shards):
    """{name: (losses per step, final params)} of three 4-step runs (float32 a whole run, the
    others its steps), "initial": the parameters they all start from, and "hard_negatives":
    ([the first batch's loss], None)."""
    root = tmp_path_factory.mktemp("options")
    # float32: a whole run (its checkpoint is the init_from tests' training run)
    cfg = C.build_config("default", OPTIONS + [f"data.shards={shards}"])
    assert loop.train(cfg, root / "float32", log=lambda text: None).steps == 4
    _, params = ck.load_for_inference(root / "float32", which="latest")
    runs = {"float32": (np.array([r["loss"] for r in _records(root / "float32", "train")]),
                        [np.asarray(x) for x in jax.tree.leaves(params)])}
    for name, extra in (("bfloat16", "model.dtype=bfloat16"),
                        ("microbatches", "loop.microbatches=4")):
        runs[name] = first_steps(shards, root / name, extra, 4)
    init_key = jax.random.split(jax.random.key(0))[0]  # the loop's key for loop.seed=0
    model = GraspDetector(C.resolve_model("swin_test"))
    start = jax.jit(lambda: init_params(model, init_key, 64))()
    runs["initial"] = (None, [np.asarray(x) for x in jax.tree.leaves(start)])
    runs["workdir"] = (root / "float32", None)
    runs["hard_negatives"] = ([first_loss(shards, root / "hard_negatives",
                                          "objective.hard_negative_weight=4")], None)
    return runs


@contextlib.contextmanager
def option_run(shards, workdir, override: str):
    """``loop.setup`` of the OPTIONS run with ``override`` (closed on exit): its iterator, its
    state and its step, without a whole run's validation, checkpoint and curves."""
    cfg = C.build_config("default", OPTIONS + [override, f"data.shards={shards}"])
    run = loop.setup(cfg, workdir, log=lambda text: None)
    try:
        yield run
    finally:
        run.close()


def first_steps(shards, workdir, override: str, n: int):
    """(losses, final parameters) of a run's first ``n`` steps with ``override``."""
    with option_run(shards, workdir, override) as run:
        losses = np.array([loop.train_one_step(run)["loss"] for _ in range(n)])
        return losses, [np.asarray(x) for x in jax.tree.leaves(jax.device_get(run.state.params))]


def first_loss(shards, workdir, override: str) -> float:
    """The weighted loss of a run's first batch at its initial parameters, forward only (one
    program instead of a train step): the batch from the run's iterator (it reads what the
    objective needs), the loss function of its objective."""
    with option_run(shards, workdir, override) as run:
        batch = run.to_device(next(run.train_it))
        loss_fn = jax.jit(make_loss_fn(GraspDetector(run.cfg.model), run.cfg.objective),
                          static_argnums=3)
        loss, _ = loss_fn(run.state.params, batch, jax.random.fold_in(run.step_key, 0), True)
        return float(loss)


def test_init_from_a_training_run_takes_its_final_encoder(option_runs):
    """--init-from WORKDIR (pretraining): the encoder is the run's latest parameters' encoder,
    the decoder and head keep the fresh values; another model's run is refused by name."""
    workdir = option_runs["workdir"][0]
    _, trained = ck.load_for_inference(workdir, which="latest")
    shapes = ck.abstract_params(C.resolve_model("swin_test"), 64)
    fresh = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    messages = []
    merged = init_from.params_from(str(workdir), fresh, messages.append)
    for got, want in zip(jax.tree.leaves(merged["encoder"]), jax.tree.leaves(trained["encoder"]),
                         strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert any(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(merged["encoder"]))
    others = {k: v for k, v in merged.items() if k != "encoder"}
    assert others and all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(others))
    assert messages == [f"init: {len(jax.tree.leaves(trained['encoder']))} encoder arrays from "
                        f"{workdir} (the raw parameters of step 4)"]
    wider = ck.abstract_params(C.apply_override(C.build_config("default", ["model=swin_test"]),
                                                "model.encoder.embed_dim=32").model, 64)
    with pytest.raises(WeightImportError, match=f"{workdir}: merge_encoder_params: shape mismatch"):
        init_from.params_from(str(workdir), jax.tree.map(
            lambda s: np.zeros(s.shape, s.dtype), wider), messages.append)


def test_init_scope_all_starts_the_run_from_every_final_parameter(option_runs, shards,
                                                                   tmp_path):
    """init_scope=all: the run's starting parameters are the init_from run's final ones, the
    decoder and heads included; another model's run and an encoder-only file are refused."""
    workdir = option_runs["workdir"][0]
    _, trained = ck.load_for_inference(workdir, which="latest")
    cfg = C.build_config("default", OPTIONS + [f"data.shards={shards}", f"init_from={workdir}",
                                               "init_scope=all"])
    lines = []
    run = loop.setup(cfg, tmp_path / "run", log=lines.append)
    try:
        started = jax.tree.map(np.asarray, run.state.params)
    finally:
        run.close()
    for got, want in zip(jax.tree.leaves(started), jax.tree.leaves(trained), strict=True):
        np.testing.assert_array_equal(got, np.asarray(want))
    initial = jax.tree.unflatten(jax.tree.structure(started), option_runs["initial"][1])
    heads = [k for k in started if k != "encoder"]
    assert heads and any(  # what init_scope=encoder would have left fresh was replaced too
        not np.array_equal(a, b) for k in heads
        for a, b in zip(jax.tree.leaves(started[k]), jax.tree.leaves(initial[k]), strict=True))
    n = len(jax.tree.leaves(trained))
    assert f"init: all {n} arrays from {workdir} (the raw parameters of step 4)" in lines
    wider = ck.abstract_params(C.apply_override(C.build_config("default", ["model=swin_test"]),
                                                "model.encoder.embed_dim=32").model, 64)
    with pytest.raises(ck.CheckpointError, match="init_scope=all: .* do not fit the model"):
        init_from.params_from(str(workdir), wider, lines.append, scope="all")
    (tmp_path / "w").mkdir()
    np.savez(tmp_path / "w" / "encoder_params.npz", x=np.zeros(1))
    with pytest.raises(C.ConfigError, match="imported weights hold an encoder only"):
        init_from.params_from(str(tmp_path / "w"), trained, lines.append, scope="all")


def test_microbatches_give_the_update_of_one_whole_batch(option_runs):
    """loop.microbatches=4: four slices of one image each, gradients summed with the whole
    batch's loss normalisers, one update: the same losses and parameters as batch 4 at once."""
    losses, params = option_runs["microbatches"]
    ref_losses, ref_params = option_runs["float32"]
    moved = max(float(np.max(np.abs(a - b)))
                for a, b in zip(ref_params, option_runs["initial"][1], strict=True))
    assert len(losses) == 4 and moved > 1e-3  # it trained: equality is not trivial
    np.testing.assert_allclose(losses, ref_losses, rtol=MICRO_LOSS_RTOL)
    for a, b in zip(params, ref_params, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=MICRO_PARAM_ATOL)


def test_hard_negative_weight_reaches_the_loss_through_the_config(option_runs):
    """objective.hard_negative_weight=4: the run's iterator reads the shards' cneg rectangles
    and the first loss (same parameters, same batch) is the float32 run's plus three more
    times the marked cells' confidence terms: strictly larger, finite."""
    losses, _ = option_runs["hard_negatives"]
    ref_losses, _ = option_runs["float32"]
    assert np.all(np.isfinite(losses))
    assert losses[0] > ref_losses[0] * (1 + 1e-4)


def test_bf16_compute_trains_close_to_float32(option_runs):
    """model.dtype=bfloat16: the run trains (finite, float32 master weights that differ from
    the float32 run's by rounding only) and its losses stay within 1 % of float32's."""
    losses, params = option_runs["bfloat16"]
    ref_losses, ref_params = option_runs["float32"]
    assert np.all(np.isfinite(losses))
    np.testing.assert_allclose(losses, ref_losses, rtol=BF16_LOSS_RTOL)
    assert all(p.dtype == np.float32 for p in params)
    diffs = [float(np.max(np.abs(a - b))) for a, b in zip(params, ref_params, strict=True)]
    assert 0 < max(diffs) < 1e-2  # bf16 did compute (not silently float32), and closely
