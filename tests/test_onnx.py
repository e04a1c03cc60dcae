"""The ONNX graph of a bundle and the JAX-free runtime: the export's graph reproduces the live
model, ``load(..., runtime="onnx")`` gives the JAX runtime's outputs and grasps, and
``predict --runtime onnx`` / ``serve --runtime onnx`` run in a process where ``import jax``
fails. One conversion of the suite's tiny model (tests/tiny.py) serves the module; the export
CLI converts once more (jax2onnx's first conversion in a process spends most of its time
finding its plugins)."""

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")  # the extras 'onnx' and 'onnx-export' (in 'dev')
pytest.importorskip("jax2onnx")

from tiny import TINY  # noqa: E402

from graspformer_jax import configs as config_lib  # noqa: E402
from graspformer_jax import inference  # noqa: E402
from graspformer_jax.inference import bundle as bundle_lib  # noqa: E402
from graspformer_jax.inference.export import export_bundle  # noqa: E402
from graspformer_jax.inference.export_onnx import tie_aware_max_abs_diff  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
IMAGE = ROOT / "graspformer_jax" / "assets" / "cornell_mini" / "01" / "pcd0105r.png"
SIZE = 64
SETTINGS = inference.DecodeSettings(max_grasps=5)  # what the fixture's export stores
TRAIN_DATA = {"source_ids": ["cornell/01/pcd0100"], "source_sizes": {"640x480": 1}}
# What the JAX-free process refuses to import: the runtime must not need any of them.
NO_JAX = """
import importlib.abc, runpy, sys
class NoJax(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("jax", "jaxlib", "flax", "optax", "orbax"):
            raise ImportError(f"{name}: blocked, this process runs without JAX")
sys.meta_path.insert(0, NoJax())
sys.argv = sys.argv[1:]
try:
    runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
finally:
    assert not [m for m in sys.modules if m.split(".")[0] in ("jax", "flax")], "jax loaded"
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory, random_params):
    """The tiny model's checkpoint exported by the CLI with its ONNX graph: ``(cfg, params,
    bundle folder, bundle.json)``."""
    import optax

    from experiments import export as export_cli
    from graspformer_jax.training import checkpoints as ck
    from graspformer_jax.training.state import TrainState

    cfg = config_lib.build_config("default", list(TINY))
    params = random_params(cfg.model, SIZE)
    work = tmp_path_factory.mktemp("onnx")
    ckpt = ck.Checkpointer(work / "run" / "checkpoints", async_save=False)
    ckpt.save(4, TrainState(step=np.array(4, np.int32), params=params,
                            opt_state=optax.sgd(0.1).init(params)),
              iterator_state={}, val_accuracy=None,
              meta={"config": config_lib.to_dict(cfg), "train_data": TRAIN_DATA})
    ckpt.close()
    out = work / "bundle"
    assert export_cli.main(["--checkpoint", str(work / "run"), "--out", str(out), "--format",
                            "onnx", "--candidates", "30", "--max-grasps", "5"]) == 0
    return cfg, params, out, json.loads((out / bundle_lib.BUNDLE_JSON).read_text())


def images(n, seed=1):
    return np.random.default_rng(seed).integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)


def test_the_graph_is_checked_against_the_live_model_and_recorded(exported):
    _, _, out, meta = exported
    assert (out / bundle_lib.ONNX_FILE).is_file() and meta["formats"] == ["jax", "onnx"]
    record = meta["onnx"]
    assert record["file"] == bundle_lib.ONNX_FILE and record["symbolic_batch"]
    assert record["outputs"] == list(bundle_lib.OUTPUT_NAMES) and record["opset"] == 17
    check = record["verification"]
    assert check["images"] == 2 and set(check["max_abs_diff"]) == set(bundle_lib.OUTPUT_NAMES)
    assert max(check["max_abs_diff"].values()) <= 1e-4
    assert json.loads((out / bundle_lib.BUNDLE_JSON).read_text())["onnx"] == record


def test_the_onnx_runtime_gives_the_jax_runtimes_outputs_and_grasps(exported):
    """Batch 3 (never seen at export: the batch is symbolic): every output within 1e-4 of the
    jax.export function's, and the same grasps after the shared host decoding."""
    _, _, out, _ = exported
    onnx_model = inference.load(out, runtime="onnx")
    jax_model = inference.load(out)
    assert onnx_model.runtime == "onnx" and onnx_model.batch is None
    batch = images(3)
    got, want = onnx_model.run_batch(batch), jax_model.run_batch(batch)
    assert got["grasps"].shape == (3, 30, 5) and got["heatmap"].shape == (3, 8, 8)
    assert max(tie_aware_max_abs_diff(got, want).values()) <= 1e-4
    assert not np.allclose(got["scores"][0], got["scores"][1])  # not a vacuous comparison
    a, b = onnx_model.predict_arrays([IMAGE]), jax_model.predict_arrays([IMAGE])
    assert len(a[0].grasps) == len(b[0].grasps) == SETTINGS.max_grasps
    np.testing.assert_allclose(a[0].grasps, b[0].grasps, rtol=0, atol=1e-3)
    assert onnx_model.settings == jax_model.settings == SETTINGS  # the bundle's own


def test_tie_aware_difference_by_hand():
    """Two rows whose scores tie within 1e-5 may come in either order; a real difference
    counts, and so does a score or heatmap difference."""
    want = {"scores": np.array([[0.9, 0.5, 0.5]]), "heatmap": np.zeros((1, 2, 2)),
            "grasps": np.array([[[1.0] * 5, [2.0] * 5, [3.0] * 5]]),
            "classes": np.array([[0, 1, 2]])}
    swapped = {**want, "scores": want["scores"] + [[0, 1e-6, 0]],
               "grasps": want["grasps"][:, [0, 2, 1]], "classes": want["classes"][:, [0, 2, 1]]}
    diff = tie_aware_max_abs_diff(swapped, want)
    assert diff["grasps"] == 0 and diff["classes"] == 0 and diff["scores"] == pytest.approx(1e-6)
    moved = {**want, "grasps": want["grasps"] + [[[0] * 5, [0] * 5, [0, 0, 0.25, 0, 0]]],
             "heatmap": want["heatmap"] + 0.125}
    diff = tie_aware_max_abs_diff(moved, want)
    assert diff["grasps"] == 0.25 and diff["heatmap"] == 0.125


def run_without_jax(module: str, *args: str, **popen) -> subprocess.Popen:
    """``python -m module args`` in a process where ``import jax`` (and flax, optax, orbax)
    fails."""
    return subprocess.Popen([sys.executable, "-c", NO_JAX, module, *args], cwd=ROOT,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, **popen)


def test_predict_runtime_onnx_runs_where_jax_cannot_be_imported(exported, capsys):
    """The CLI in a JAX-less process prints the grasps the JAX runtime's CLI prints."""
    from experiments import predict

    _, _, out, _ = exported
    proc = run_without_jax("experiments.predict", "--checkpoint", str(out), "--runtime", "onnx",
                           str(IMAGE), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-3000:]
    assert "[runtime: onnx]" in stderr
    assert predict.main(["--checkpoint", str(out), str(IMAGE)]) == 0
    got, want = json.loads(stdout)[0]["grasps"], json.loads(capsys.readouterr().out)[0]["grasps"]
    assert len(got) == len(want) == SETTINGS.max_grasps
    for g, w in zip(got, want, strict=True):
        assert g["class"] == w["class"] and abs(g["score"] - w["score"]) <= 1.1e-4
        for key in ("x", "y", "w", "h", "theta_deg"):
            assert abs(g[key] - w[key]) <= 0.011, (key, g, w)


def test_serve_runtime_onnx_answers_where_jax_cannot_be_imported(exported):
    _, _, out, _ = exported
    proc = run_without_jax("experiments.serve", "--checkpoint", str(out), "--runtime", "onnx",
                           "--port", "0", "--max-batch", "2", stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT)
    try:
        lines, url, deadline = [], None, time.time() + 300
        while url is None and time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip())
            url = line.split()[1] if line.startswith("ready: ") else None
        assert url, "the service did not start:\n" + "\n".join(lines)
        post = urllib.request.Request(f"{url}/predict", data=IMAGE.read_bytes(),
                                      headers={"Content-Type": "image/png"})
        with urllib.request.urlopen(post, timeout=60) as resp:
            body = json.loads(resp.read())
        local = inference.load(out, runtime="onnx", precompile=False).predict(IMAGE)
        assert [g["score"] for g in body["grasps"]] == [g["score"] for g in local]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_bundle_without_a_graph_and_a_missing_runtime_are_clear_errors(exported, tmp_path,
                                                                         monkeypatch, capsys):
    import graspformer_jax.inference
    from experiments import predict

    cfg, params, out, _ = exported
    plain = tmp_path / "plain"
    export_bundle(cfg, params, plain, top_k=30, verify=False)
    with pytest.raises(inference.InferenceError, match=r"plain: the bundle has no ONNX graph"):
        inference.load(plain, runtime="onnx")
    assert predict.main(["--checkpoint", str(tmp_path), "--runtime", "onnx", str(IMAGE)]) == 2
    assert "not an exported bundle; --runtime onnx runs a bundle's model.onnx" in \
        capsys.readouterr().err
    # As if the extra were not installed: onnxruntime cannot be imported, nor what imports it.
    monkeypatch.delitem(sys.modules, "graspformer_jax.inference.runtime_onnx", raising=False)
    monkeypatch.delattr(graspformer_jax.inference, "runtime_onnx", raising=False)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(inference.InferenceError, match=r"pip install -e '\.\[onnx\]'"):
        inference.load(out, runtime="onnx")
    monkeypatch.setitem(sys.modules, "jax2onnx", None)
    with pytest.raises(inference.InferenceError, match=r"pip install -e '\.\[onnx-export\]'"):
        export_bundle(cfg, params, tmp_path / "none", formats=("jax", "onnx"), verify=False)
    assert not (tmp_path / "none").exists()


def test_exporting_a_bundle_again_as_a_shipped_model_keeps_it(exported, tmp_path):
    """``export --checkpoint BUNDLE --name NAME``: the same parameters, settings, origin and
    training images; the ONNX graph by default for a shipped model (here ``--format jax``, the
    conversion being the fixture's)."""
    from experiments import export as export_cli

    _, _, out, meta = exported
    again = tmp_path / "demo"
    argv = ["--checkpoint", str(out), "--name", "demo", "--out", str(again),
            "--accuracy", "1/1 top-1", "--accuracy-source", "docs/x.md"]
    src = export_cli.open_source(out)
    assert export_cli.export_options(export_cli.build_parser().parse_args(argv), src)[
        "formats"] == ("jax", "onnx")
    assert export_cli.main([*argv, "--format", "jax"]) == 0
    new = json.loads((again / bundle_lib.BUNDLE_JSON).read_text())
    assert new["formats"] == ["jax"] and not (again / bundle_lib.ONNX_FILE).exists()
    for key in ("decode", "crop", "top_k", "refine_angle", "tta", "train_data",
                "class_names", "image_size"):
        assert new[key] == meta[key], key
    assert new["decode"]["max_grasps"] == 5
    # a shipped model names its run folder as its training command does, not this machine's
    assert new["origin"] == {**meta["origin"], "checkpoint": "runs/run/checkpoints/4"}
    assert (again / bundle_lib.PARAMS_FILE).read_bytes() == \
        (out / bundle_lib.PARAMS_FILE).read_bytes()
    record = json.loads((again / "record.json").read_text())
    assert record["reproduce"]["checkpoint"] == new["origin"]
    assert "previous_export" not in record["reproduce"]  # the source bundle had no record
    batch = images(2, seed=5)
    np.testing.assert_array_equal(inference.load(again).run_batch(batch)["grasps"],
                                  inference.load(out).run_batch(batch)["grasps"])
