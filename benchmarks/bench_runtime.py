"""A robot's frame through both runtimes, stage by stage, and a new process's first grasps.

    JAX_PLATFORMS=cpu /work/bin/quiet python benchmarks/bench_runtime.py     # the issue's run
    JAX_PLATFORMS=cpu python benchmarks/bench_runtime.py --quick

For a shipped model (``--model``, default ``cornell``) and one 640x480 PNG (``--image``), per
frame and for each runtime (``jax``: XLA through the bundle's ``jax.export``; ``onnx``:
onnxruntime on its ``model.onnx``), batch 1 and 8: **decode** (``read_rgb`` of the file),
**crop/resize** (``Predictor.prepare``), **network** (``Predictor.run_batch``: the device
function, network + top-K candidates), **post-processing** (``decode.select_candidates``,
``to_original`` and ``grasp_records``: threshold, NMS, ranking, back to the image's pixels),
**predict** (``Predictor.predict_arrays`` of the decoded frame: crop, network and
post-processing) and **predict tta** (the same with the test-time augmentation ``--tta``,
default ``flip,rot90``: 8 views, the shipped ``cornell``'s default), median and p99 in ms per
frame (a batch's time / 8 at batch 8). The baseline, timed in the same rounds: the
post-processing with the NMS it replaced (shapely's overlay of every candidate pair, then the
greedy pass). Rounds alternate the runtimes' order.

Then a new process's time from its start to its first grasps (``inference.load`` +
``predict`` of the file) and its peak RSS (``wait4``), the runtimes alternated, ``--starts``
each after one unmeasured start (for jax: the one that fills the compilation cache, in a
temporary folder). Then the ONNX path against the JAX path on every image of a folder per
shipped model (``--check``): the device outputs' largest difference (rows whose scores tie
within 1e-5 compared with their closest tie) and the decoded grasps (the images whose grasps
differ by more than 1e-3 px, and whether they are the same set).

Every other stage loads the model single-pass (``tta="none"``), a bundle's recorded test-time
augmentation left off: they are one pass's, and the robot's fast path is one pass.

Writes ``benchmarks/results/runtime.json`` and ``runtime.md`` (``--name`` elsewhere).
Goals (issue 45): post-processing <= 2 ms per frame; predict <= 1.3x the network alone; onnx:
first grasps <= 1 s after the process starts, peak RSS <= 150 MiB, batch-1 latency within
10 % of XLA's or better; outputs within 1e-4 of the JAX path's, the same grasps.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import load_average, machine_info, write_results  # noqa: E402
from graspformer_jax import geometry, inference  # noqa: E402
from graspformer_jax.data import transforms  # noqa: E402
from graspformer_jax.data.readers.sample import read_rgb  # noqa: E402
from graspformer_jax.evaluation import decode  # noqa: E402
from graspformer_jax.inference.export_onnx import tie_aware_max_abs_diff  # noqa: E402
from graspformer_jax.inference.tta import with_tta  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
IMAGE = ROOT / "graspformer_jax" / "assets" / "cornell_mini" / "01" / "pcd0105r.png"
CHECKS = (f"cornell:{SHARED / 'cornell_sample' / '01' / '*r.png'}",
          f"scenes:{SHARED / 'jacquard_scenes' / 'JPEGImages' / '102[4-9]?.jpg'}")
RUNTIMES = ("jax", "onnx")
STAGES = ("decode", "crop_resize", "network", "post_processing", "post_processing_shapely",
          "predict", "predict_tta")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python benchmarks/bench_runtime.py",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="cornell", help="shipped model or bundle (default: "
                                                      "%(default)s)")
    p.add_argument("--image", default=str(IMAGE), help="the frame, a 640x480 PNG (default: "
                                                       "a Cornell image of the package)")
    p.add_argument("--tta", default="flip,rot90", metavar="SPEC",
                   help="the predict tta stage's test-time augmentation (default: %(default)s)")
    p.add_argument("--rounds", type=int, default=10, help="rounds, runtimes alternated "
                                                          "(default: %(default)s)")
    p.add_argument("--calls", type=int, default=20,
                   help="calls per stage and round at batch 1; batch 8 a quarter of them "
                        "(default: %(default)s)")
    p.add_argument("--starts", type=int, default=3,
                   help="measured new processes per runtime (default: %(default)s)")
    p.add_argument("--check", nargs="*", default=list(CHECKS), metavar="MODEL:GLOB",
                   help="images for the agreement check (default: the 70 Cornell images and "
                        "the 60 test scenes, 10240-10299)")
    p.add_argument("--quick", action="store_true", help="2 rounds of 5 calls, 1 start, "
                                                        "8 images per check (default: off)")
    p.add_argument("--name", default="runtime", help="results/<name>.json (default: "
                                                     "%(default)s)")
    return p


def shapely_nms(grasps, scores, iou_threshold, classes=None, max_keep=None):
    """The NMS the vectorised one replaced: shapely's overlay of every pair, then greedy."""
    import shapely

    grasps = np.asarray(grasps, np.float64).reshape(-1, 5)
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    if len(order) == 0 or iou_threshold >= 1:
        return order
    polys = shapely.polygons(geometry.grasps_to_rectangles(grasps[order]))
    inter = shapely.area(shapely.intersection(polys[:, None], polys[None, :]))
    area = shapely.area(polys)
    ious = inter / np.maximum(area[:, None] + area[None, :] - inter, 1e-12)
    if classes is not None:
        cls = np.asarray(classes)[order]
        ious = np.where(cls[:, None] == cls[None, :], ious, 0.0)
    dropped, keep = np.zeros(len(order), bool), []
    for i in range(len(order)):
        if not dropped[i]:
            keep.append(i)
            dropped |= ious[i] > iou_threshold
    return order[np.asarray(keep, np.int64)]


@contextlib.contextmanager
def nms_replaced_by(fn):
    original = decode.rotated_nms
    decode.rotated_nms = fn
    try:
        yield
    finally:
        decode.rotated_nms = original


def single_pass(model: str, runtime: str):
    """The model on ``runtime``, one pass a frame whatever TTA its bundle records."""
    return inference.load(model, runtime=runtime, tta="none")


def stage_calls(predictor, image_path: str, batch: int, with_tta) -> dict:
    """``{stage: zero-argument call}`` for one runtime at ``batch`` frames (``with_tta``: the
    same model with the test-time augmentation, for ``predict_tta``)."""
    rgb = read_rgb(image_path)
    model_input, box, _ = predictor.prepare(rgb)
    inputs = np.stack([model_input] * batch)
    out = predictor.run_batch(inputs)
    s, names = predictor.image_size, predictor.class_names

    def post():
        rows = decode.select_candidates(out, **predictor.settings.select_kwargs())
        return [decode.grasp_records(transforms.to_original(r, box, s), names) for r in rows]

    def post_shapely():
        with nms_replaced_by(shapely_nms):
            return post()

    return {"decode": lambda: [read_rgb(image_path) for _ in range(batch)],
            "crop_resize": lambda: [predictor.prepare(rgb) for _ in range(batch)],
            "network": lambda: predictor.run_batch(inputs), "post_processing": post,
            "post_processing_shapely": post_shapely,
            "predict": lambda: predictor.predict_arrays([rgb] * batch),
            "predict_tta": lambda: with_tta.predict_arrays([rgb] * batch)}


def time_ms(fn, calls: int) -> list[float]:
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        out.append(1000 * (time.perf_counter() - t0))
    return out


def latency(args) -> dict:
    """Per-frame ms of every stage, runtime and batch: ``{runtime: {batch: {stage: stats}}}``."""
    models = {rt: single_pass(args.model, rt) for rt in RUNTIMES}
    tta = {rt: with_tta(models[rt], args.tta) for rt in RUNTIMES}  # the same loaded model
    calls = {rt: {b: stage_calls(models[rt], args.image, b, tta[rt]) for b in (1, 8)}
             for rt in RUNTIMES}
    samples = {rt: {b: {st: [] for st in STAGES} for b in (1, 8)} for rt in RUNTIMES}
    per_stage = {1: args.calls, 8: max(2, args.calls // 4)}
    for r in range(args.rounds):
        for rt in (RUNTIMES if r % 2 == 0 else RUNTIMES[::-1]):
            for b in (1, 8):
                for st in STAGES:
                    fn = calls[rt][b][st]
                    fn()  # warm: the first call after another runtime's may pay for caches
                    samples[rt][b][st] += [ms / b for ms in time_ms(fn, per_stage[b])]
    return {rt: {str(b): {st: summary(v) for st, v in by_stage.items()}
                 for b, by_stage in by_batch.items()} for rt, by_batch in samples.items()}


def summary(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": round(float(np.median(a)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3), "n": len(ms)}


# The child's peak RSS is its VmHWM: the high-water mark of its own address space, which
# begins at exec (wait4's ru_maxrss would count the parent's pages the fork copied).
FIRST_GRASPS = """
import sys
from graspformer_jax import inference
grasps = inference.load(sys.argv[1], runtime=sys.argv[2], tta="none").predict(sys.argv[3])
print("FIRST", len(grasps), "jax" in sys.modules, flush=True)
sys.stdin.readline()  # the parent has read the clock
with open("/proc/self/status") as f:
    print(next(int(x.split()[1]) for x in f if x.startswith("VmHWM:")), flush=True)
"""


def one_start(model: str, runtime: str, image: str, env: dict) -> dict:
    """Seconds from starting ``python`` to its first grasps printed, and its peak RSS."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", FIRST_GRASPS, model, runtime, image],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    line = proc.stdout.readline()
    first = time.perf_counter() - t0
    rest, _ = proc.communicate("\n", timeout=60)
    words = line.split()
    if proc.returncode != 0 or not words or words[0] != "FIRST":
        raise RuntimeError(f"{runtime}: the new process failed ({proc.returncode}): {line!r}")
    return {"first_grasps_s": round(first, 3), "peak_rss_mib": round(int(rest) / 1024, 1),
            "grasps": int(words[1]), "jax_imported": words[2] == "True"}


def new_process(args) -> dict:
    """Alternated starts per runtime after one unmeasured start each (it fills jax's cache)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "GRASPFORMER_JAX_CACHE": cache, "PYTHONPATH": str(ROOT)}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        runs = {rt: [] for rt in RUNTIMES}
        first = {rt: one_start(args.model, rt, args.image, env) for rt in RUNTIMES}
        for i in range(args.starts):
            for rt in (RUNTIMES if i % 2 == 0 else RUNTIMES[::-1]):
                runs[rt].append(one_start(args.model, rt, args.image, env))
    return {rt: {"empty_cache_start": first[rt], "starts": runs[rt],
                 "median_first_grasps_s": statistics.median(r["first_grasps_s"] for r in runs[rt]),
                 "max_peak_rss_mib": max(r["peak_rss_mib"] for r in runs[rt]),
                 "jax_imported": any(r["jax_imported"] for r in runs[rt])} for rt in RUNTIMES}


def agreement(model: str, pattern: str, limit: int | None) -> dict:
    """Both runtimes on every image of ``pattern``: device outputs and decoded grasps."""
    files = sorted(glob.glob(pattern))[:limit]
    models = {rt: single_pass(model, rt) for rt in RUNTIMES}
    outs = {rt: [] for rt in RUNTIMES}
    rows = {rt: [] for rt in RUNTIMES}
    for i in range(0, len(files), 8):
        chunk = files[i:i + 8]
        inputs = np.stack([models["jax"].prepare(f)[0] for f in chunk])
        for rt in RUNTIMES:
            outs[rt].append(models[rt].run_batch(inputs))
            rows[rt] += [p.grasps for p in models[rt].predict_arrays(chunk)]
    joined = {rt: {k: np.concatenate([o[k] for o in outs[rt]]) for k in outs[rt][0]}
              for rt in RUNTIMES}
    differ = []
    for f, a, b in zip(files, rows["jax"], rows["onnx"], strict=True):
        if a.shape != b.shape or (a.size and np.abs(a - b).max() > 1e-3):
            same_set = a.shape == b.shape and all(
                np.abs(b[:, :6] - r[:6]).max(axis=1).min() <= 1e-3 for r in a)
            differ.append({"image": Path(f).name, "same_set_of_boxes_and_classes": same_set})
    return {"model": model, "images": len(files), "pattern": pattern,
            "device_max_abs_diff": tie_aware_max_abs_diff(joined["onnx"], joined["jax"]),
            "images_with_other_grasps": differ}


def goals(lat: dict, start: dict, checks: list[dict]) -> dict:
    j, o = lat["jax"]["1"], lat["onnx"]["1"]
    worst = max(max(c["device_max_abs_diff"].values()) for c in checks) if checks else None
    return {
        "post_processing_ms_jax_b1": j["post_processing"]["median_ms"],
        "post_processing_le_2ms": j["post_processing"]["median_ms"] <= 2.0,
        "predict_over_network_jax_b1": round(j["predict"]["median_ms"]
                                             / j["network"]["median_ms"], 3),
        "predict_le_1.3x_network": j["predict"]["median_ms"] <= 1.3 * j["network"]["median_ms"],
        "onnx_first_grasps_le_1s": start["onnx"]["median_first_grasps_s"] <= 1.0,
        "onnx_peak_rss_le_150mib": start["onnx"]["max_peak_rss_mib"] <= 150,
        "onnx_over_jax_network_b1": round(o["network"]["median_ms"]
                                          / j["network"]["median_ms"], 3),
        "onnx_within_10pct_b1": o["network"]["median_ms"] <= 1.1 * j["network"]["median_ms"],
        "predict_tta_over_predict_jax_b1": round(j["predict_tta"]["median_ms"]
                                                 / j["predict"]["median_ms"], 3),
        "onnx_over_jax_predict_b1": round(o["predict"]["median_ms"]
                                          / j["predict"]["median_ms"], 3),
        "worst_device_diff": worst, "outputs_within_1e-4": worst is not None and worst <= 1e-4,
        "images_with_other_grasps": sum(len(c["images_with_other_grasps"]) for c in checks),
    }


def table(payload: dict) -> str:
    lat, start, g = payload["latency"], payload["new_process"], payload["goals"]
    lines = [f"Machine: {payload['machine']['cpu_model']}, {payload['nproc']} cores, load "
             f"{payload['load_before']} before; model `{payload['model']}`, "
             f"{payload['image_shape'][1]}x{payload['image_shape'][0]} frame; predict tta: "
             f"`{payload['tta']}`.", "",
             "| stage, ms per frame (median / p99) | jax b1 | onnx b1 | jax b8 | onnx b8 |",
             "|---|---|---|---|---|"]
    for st in STAGES:
        cells = [f"{lat[rt][b][st]['median_ms']:.2f} / {lat[rt][b][st]['p99_ms']:.2f}"
                 for b in ("1", "8") for rt in RUNTIMES]
        lines.append(f"| {st.replace('_', ' ')} | " + " | ".join(cells) + " |")
    lines += ["", "| new process | first grasps (median s) | peak RSS (max MiB) | jax imported |",
              "|---|---|---|---|"]
    lines += [f"| {rt} | {start[rt]['median_first_grasps_s']:.2f} | "
              f"{start[rt]['max_peak_rss_mib']:.0f} | {start[rt]['jax_imported']} |"
              for rt in RUNTIMES]
    lines += ["", "| agreement (onnx vs jax) | images | device outputs, max abs diff | "
              "images with other grasps |", "|---|---|---|---|"]
    for c in payload["agreement"]:
        diff = ", ".join(f"{k} {v:.2g}" for k, v in c["device_max_abs_diff"].items())
        lines.append(f"| {c['model']} | {c['images']} | {diff} | "
                     f"{len(c['images_with_other_grasps'])} |")
    lines += ["", "Goals: " + ", ".join(f"{k} = {v}" for k, v in g.items())]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.rounds, args.calls, args.starts = 2, 5, 1
    load_before = load_average()
    lat = latency(args)
    start = new_process(args)
    checks = [agreement(*spec.split(":", 1), 8 if args.quick else None) for spec in args.check]
    payload = {"model": args.model, "image": args.image, "tta": args.tta,
               "image_shape": list(read_rgb(args.image).shape), "nproc": os.cpu_count(),
               "load_before": load_before, "load_after": load_average(),
               "machine": machine_info(), "latency": lat, "new_process": start,
               "agreement": checks, "goals": goals(lat, start, checks)}
    path = write_results(args.name, payload, table(payload))
    print(table(payload))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
