"""The device check: everything an accelerator should show, in one command that writes as it goes.

    python benchmarks/device_check.py                        # one H100 / H200: <= 8 minutes
    JAX_PLATFORMS=cpu python benchmarks/device_check.py --smoke --out /tmp/dc   # CPU, ~1 min

Parts, in this order (each stops at its time budget; one that fails is recorded with its error
and the rest go on; ``device_check.json`` and ``.md`` are rewritten after every part, and once
more when the whole ``--budget`` runs out, whatever part is running then):

* ``environment``: the devices, library versions, the host;
* ``matmul``: jitted square matmuls in bfloat16 and float32 (``common.measure_matmul_limit``),
  the rates every MFU below is taken against;
* ``train_bfloat16`` / ``train_float32``: the ``paper`` recipe's train step (Swin-T detector at
  224², batch 64, targets + loss + backward + its SGD; ``bench_model.detector_train``) on a
  synthetic batch: compile time, images/s, FLOPs from XLA's cost analysis of the compiled
  step, MFU = those FLOPs per second over the same dtype's matmul rate, peak device memory;
* ``bundle``: a randomly initialised detector exported as an inference bundle
  (``inference.export.export_bundle``), loaded back; the serialized function at batch 1
  (median, p99, frames/s beside the paper's 47.6 FPS) and batch 32, host image in, host
  candidates out, parameters resident; and ``Predictor.run_batch`` as shipped;
* ``jax_encoder``: the Swin-T encoder alone as timm runs it (``jax_cases``): the toy-loss train
  step at batch 64 in bf16 and the float32 forward at batch 1;
* ``timm``: timm's Swin-T on the same device (``bench_torch.py --device-check``, its own
  process): the train step at batch 64 under AMP bf16 and the forward at batch 1; skipped, with
  the reason, when torch or timm is missing. Ratios JAX / timm come out of the last two parts;
* ``paper_run``: the ``paper`` recipe in bf16 on the embedded 20-image Cornell sample for the
  rest of its budget (epochs and the step decay scaled so that the recipe's three learning-rate
  phases fill it): the loss curve, no NaN, and the validation accuracy at the end.

``--smoke`` runs the same parts at tiny sizes (the ``swin_test`` model at 64 px, batch 4,
seconds-long budgets, the paper run for its 8 minimum steps): the test suite runs it, so the
script is known to work, and to write the full table shape, before an accelerator is ever at
hand.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import importlib.util
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

from common import (  # noqa: E402
    compiled_flops,
    load_average,
    machine_info,
    measure_matmul_limit,
    time_budgeted,
    write_atomic,
)

NAME = "device_check"
PAPER_FPS = 47.6  # the paper's Cornell frame rate (RTX 2080 Ti)
PARTS = ("environment", "matmul", "train_bfloat16", "train_float32", "bundle", "jax_encoder",
         "timm", "paper_run")
LIBRARIES = ("jax", "jaxlib", "jax-cuda13-plugin", "jax-cuda12-plugin", "flax", "optax",
             "orbax-checkpoint", "numpy", "opencv-python-headless", "shapely", "torch", "timm")
#: The aims of issue 37 for an accelerator: (figure path, comparison, threshold, text).
GOALS = (
    ("train_bfloat16.mfu", ">=", 0.40, "bf16 train-step MFU >= 40 %"),
    ("bundle.device_b1.median_ms", "<=", 2.0, "batch-1 latency through the bundle <= 2 ms"),
    ("ratios.train_b64_bf16", ">=", 1.0, "JAX / timm train step (encoder, b64, bf16) >= 1.0"),
    ("ratios.forward_b1", ">=", 2.0, "JAX / timm forward at batch 1 (encoder) >= 2.0"),
)


class SkipPart(Exception):
    """A part that cannot run here (the reason is recorded)."""


@dataclasses.dataclass(frozen=True)
class Sizes:
    """What a run measures. ``budgets``: seconds per part; ``total_s``: the whole run's."""

    model: str = "swin_t"  # a detector_config name, or "smoke" (smoke_model)
    image_size: int = 224
    train_batch: int = 64
    throughput_batch: int = 32
    matmul_n: int = 8192
    max_calls: int = 300
    paper_rotations: int = 18
    paper_eval_batch: int = 32
    paper_min_steps: int = 30  # the paper run trains at least this long, budget or not
    paper_fills_budget: bool = True  # False: the paper run stops at paper_min_steps
    total_s: float = 470.0
    budgets: dict = dataclasses.field(default_factory=lambda: {
        "environment": 20, "matmul": 15, "train_bfloat16": 60, "train_float32": 50,
        "bundle": 60, "jax_encoder": 35, "timm": 50, "paper_run": 200})

    def detector(self):
        """The model as ``bench_model`` and ``jax_cases`` take it: a name or a config."""
        return smoke_model() if self.model == "smoke" else self.model


def smoke_model():
    """The smoke run's detector: ``swin_test`` with one block a stage (half its compile)."""
    from graspformer_jax.configs import detector_config, swin_config

    return detector_config("swin_test", encoder=swin_config("swin_test", depths=(1, 1, 1, 1)))


SMOKE = Sizes(model="smoke", image_size=64, train_batch=4, throughput_batch=4, matmul_n=256,
              max_calls=5, paper_rotations=2, paper_eval_batch=4, paper_min_steps=8,
              paper_fills_budget=False,  # the smoke run shows the part works, not its curve
              total_s=900.0,  # a safety net: the smoke run's compiles take what they take
              budgets={"environment": 20, "matmul": 5, "train_bfloat16": 20,
                       "train_float32": 20, "bundle": 30, "jax_encoder": 20, "timm": 30,
                       "paper_run": 40})


# ----------------------------------------------------------------------------- the runner


class Check:
    """The results so far, the time left, and writing them (from the main thread or, at the
    deadline, from the watchdog)."""

    def __init__(self, sizes: Sizes, out_dir: Path, smoke: bool, torch_python: str):
        self.sizes, self.out_dir, self.torch_python = sizes, out_dir, torch_python
        self.start = time.perf_counter()
        self.deadline = self.start + sizes.total_s
        self.current: str | None = None
        self.lock = threading.Lock()
        self.results: dict = {
            "benchmark": NAME, "smoke": smoke, "complete": False,
            "sizes": dataclasses.asdict(sizes),
            "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "utc_start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "parts": {}}
        self.scratch = Path(tempfile.mkdtemp(prefix="device_check_"))

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def part(self, name: str) -> dict:
        return self.results["parts"].get(name, {})

    def figure(self, path: str):
        """A number from the results by ``part.key.key`` path (None when absent)."""
        node = {**self.results["parts"], "ratios": self.results.get("ratios", {})}
        for key in path.split("."):
            if not isinstance(node, dict) or key not in node:
                return None
            node = node[key]
        return node

    def run(self, name: str, fn) -> None:
        """Run part ``name`` as ``fn(check, budget_s) -> dict``; record and write."""
        budget = min(float(self.sizes.budgets[name]), self.left() - 2.0)
        record: dict = {"budget_s": round(budget, 1)}
        if budget < 1.0:
            record.update(status="skipped", reason="no time left in the run's budget")
        else:
            self.current, t0 = name, time.perf_counter()
            try:
                record.update(status="ok", **fn(self, budget))
            except SkipPart as why:
                record.update(status="skipped", reason=str(why))
            except Exception as err:  # a failed part is a result: record it, go on
                record.update(status="error", error=f"{type(err).__name__}: {err}"[:2000],
                              traceback=traceback.format_exc()[-3000:])
            record["seconds"] = round(time.perf_counter() - t0, 2)
            self.current = None
        with self.lock:
            self.results["parts"][name] = record
        why = record.get("reason") or record.get("error")
        print(f"[{time.perf_counter() - self.start:6.1f} s] {name}: {record['status']}"
              + (f" ({why[:300]})" if why else ""), flush=True)
        self.write()

    def write(self) -> None:
        with self.lock:
            self.results["ratios"] = ratios(self)
            self.results["goals"] = goals(self)
            self.results["elapsed_s"] = round(time.perf_counter() - self.start, 1)
            self.results["load_average"] = load_average()
            text = json.dumps(self.results, indent=1, default=str) + "\n"
            write_atomic(self.out_dir / f"{NAME}.json", text)
            write_atomic(self.out_dir / f"{NAME}.md", markdown(self.results))

    def on_deadline(self) -> None:
        """The watchdog: write what there is and end the process (a compile cannot be
        interrupted any other way)."""
        with self.lock:
            self.results["stopped"] = f"the run's {self.sizes.total_s:.0f} s budget ran out " \
                                      f"during part {self.current!r}"
            if self.current:
                self.results["parts"][self.current] = {"status": "stopped",
                                                       "reason": "the run's budget ran out"}
        self.write()
        print(f"device check: {self.results['stopped']}; results written", flush=True)
        os._exit(0)


# ----------------------------------------------------------------------------- parts


def part_environment(check: Check, budget: float) -> dict:
    import jax

    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    devices = [{"id": d.id, "platform": d.platform, "kind": d.device_kind} for d in jax.devices()]
    info = machine_info()
    return {"backend": jax.default_backend(), "devices": devices, "versions": versions,
            "python": sys.version.split()[0], "cpu_model": info.get("cpu_model"),
            "cpus": os.cpu_count(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "mem_fraction": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION")}


def part_matmul(check: Check, budget: float) -> dict:
    out = {}
    for dtype in ("bfloat16", "float32"):
        r = measure_matmul_limit(check.sizes.matmul_n, repeats=9, dtype=dtype)
        out[dtype] = {"n": r["n"], "tflops": r["gflops"] / 1e3,
                      "best_tflops": r["best_gflops"] / 1e3}
    return out


def device_peak_bytes() -> int | None:
    """The first device's peak allocation so far (None where the backend does not say)."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def planned_bytes(compiled) -> dict:
    """XLA's memory plan of a compiled program: arguments, outputs, temporaries (bytes)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend plans memory
        return {}
    if m is None:
        return {}
    return {k: int(getattr(m, f"{k}_size_in_bytes", 0)) for k in ("argument", "output", "temp")}


def part_train(dtype: str):
    def measure(check: Check, budget: float) -> dict:
        import jax
        from bench_model import detector_train

        t0 = time.perf_counter()
        s = check.sizes
        jitted, state, batch, rng = detector_train(s.detector(), s.image_size, s.train_batch,
                                                   dtype=dtype)
        batch = jax.device_put(batch)
        lowered = jitted.lower(state, batch, rng)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        compile_s = time.perf_counter() - t1
        holder = {"state": state}

        def step():
            holder["state"], metrics = compiled(holder["state"], batch, rng)
            return metrics

        left = budget - (time.perf_counter() - t0)
        timing = time_budgeted(step, budget_s=max(1.0, left - 2), max_calls=s.max_calls)
        loss = float(jax.device_get(step()["loss"]))
        return step_figures(check, dtype, compiled, timing, s.train_batch, loss,
                            lower_s=t1 - t0, compile_s=compile_s)

    return measure


def step_figures(check: Check, dtype: str, compiled, timing: dict, batch: int, loss: float,
                 **extra) -> dict:
    """images/s, FLOPs (XLA's cost analysis), MFU against ``dtype``'s matmul rate, memory."""
    flops = compiled_flops(compiled)
    achieved = flops / timing["median_s"]
    rate = check.figure(f"matmul.{dtype}.tflops")
    return {"dtype": dtype, "batch": batch, "images_per_s": batch / timing["median_s"],
            "step_ms": timing["median_s"] * 1e3, "p99_ms": timing["p99_s"] * 1e3,
            "steps_timed": timing["calls"], "xla_tflop_per_step": flops / 1e12,
            "achieved_tflops": achieved / 1e12,
            "mfu": None if not rate else achieved / (rate * 1e12),
            "peak_device_bytes": device_peak_bytes(), "planned_bytes": planned_bytes(compiled),
            "loss_finite": math.isfinite(loss), **{k: round(v, 2) for k, v in extra.items()}}


def part_bundle(check: Check, budget: float) -> dict:
    import jax
    import numpy as np
    from bench_model import model_config
    from jax import export

    from graspformer_jax.configs import get_recipe
    from graspformer_jax.inference import predictor
    from graspformer_jax.inference.export import export_bundle
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.state import init_params

    t0, s = time.perf_counter(), check.sizes
    cfg = get_recipe("paper")
    cfg = dataclasses.replace(cfg, model=model_config(s.detector()),
                              data=dataclasses.replace(cfg.data, image_size=s.image_size))
    model = GraspDetector(cfg.model)
    params = jax.jit(lambda: init_params(model, jax.random.PRNGKey(0), s.image_size))()
    folder = check.scratch / "bundle"
    meta = export_bundle(cfg, params, folder, verify=True, overwrite=True)
    export_s = time.perf_counter() - t0
    bundle = predictor.load(folder)
    exported = export.deserialize(bytearray((folder / predictor.EXPORTED_FILE).read_bytes()))
    call = jax.jit(exported.call)
    resident = jax.device_put(bundle.params)
    rng = np.random.default_rng(0)
    one = rng.integers(0, 256, (1, s.image_size, s.image_size, 3), dtype=np.uint8)
    many = rng.integers(0, 256, (s.throughput_batch, s.image_size, s.image_size, 3), np.uint8)
    share = max(1.0, (budget - (time.perf_counter() - t0)) / 3 - 1)
    host = {"block": lambda _: None, "budget_s": share, "max_calls": s.max_calls}
    b1 = time_budgeted(lambda: jax.device_get(call(resident, one)), **host)
    b32 = time_budgeted(lambda: jax.device_get(call(resident, many)), **host)
    api = time_budgeted(lambda: bundle.run_batch(one), **host)
    return {"export_s": round(export_s, 2), "platforms": meta["platforms"],
            "symbolic_batch": meta["symbolic_batch"],
            "verification_max_abs_diff": max(meta["verification"]["max_abs_diff"].values()),
            "device_b1": latency(b1, 1), "device_b32": latency(b32, s.throughput_batch),
            "predictor_b1": latency(api, 1), "paper_fps": PAPER_FPS,
            "fps_over_paper": 1.0 / b1["median_s"] / PAPER_FPS}


def latency(timing: dict, batch: int) -> dict:
    return {"batch": batch, "median_ms": timing["median_s"] * 1e3,
            "p99_ms": timing["p99_s"] * 1e3, "calls": timing["calls"],
            "fps" if batch == 1 else "images_per_s": batch / timing["median_s"]}


def part_jax_encoder(check: Check, budget: float) -> dict:
    import jax_cases

    s, t0 = check.sizes, time.perf_counter()
    out = {}
    for key, make, batch, dtype in (
            ("train_b64_bf16", jax_cases.encoder_train_fn, s.train_batch, "bfloat16"),
            ("forward_b1", jax_cases.encoder_forward_fn, 1, "float32")):
        model = s.detector()
        args = (batch, dtype, model) if key.startswith("train") else (batch, model)
        case = jax_cases._prepared(*make(*args, size=s.image_size))
        share = max(1.0, (budget - (time.perf_counter() - t0)) / (2 if not out else 1) - 1)
        timing = time_budgeted(case.call, budget_s=share, max_calls=s.max_calls,
                               block=lambda _: None)
        rate = check.figure(f"matmul.{dtype}.tflops")
        flops = case.meta["model_gflop"] * 1e9
        out[key] = {"batch": batch, "dtype": dtype, "images_per_s": batch / timing["median_s"],
                    "median_ms": timing["median_s"] * 1e3, "p99_ms": timing["p99_s"] * 1e3,
                    "calls": timing["calls"], "compile_s": round(case.meta["compile_s"], 2),
                    "model_tflop": flops / 1e12,
                    "mfu": None if not rate else flops / timing["median_s"] / (rate * 1e12)}
    return out


def part_timm(check: Check, budget: float) -> dict:
    import jax

    python = check.torch_python
    if python == sys.executable:
        missing = [m for m in ("torch", "timm") if importlib.util.find_spec(m) is None]
        if missing:
            raise SkipPart(f"{', '.join(missing)} not installed in {python} (bench_torch.py "
                           "needs torch and timm; give --torch-python for another interpreter)")
    device = "cuda" if jax.default_backend() == "gpu" else "cpu"
    out = check.scratch / "timm.json"
    batch = check.sizes.train_batch if device == "cuda" else 2
    command = [python, str(HERE / "bench_torch.py"), "--device-check", str(out),
               "--device", device, "--train-batch", str(batch), "--forward-batch", "1",
               "--budget", str(max(4.0, budget - 25.0)), "--max-calls",
               str(check.sizes.max_calls), "--threads", str(os.cpu_count())]
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=budget,
                              check=False)
    except subprocess.TimeoutExpired as err:
        raise RuntimeError(f"timm worker overran its {budget:.0f} s budget") from err
    if proc.returncode != 0:
        raise RuntimeError(f"timm worker exited {proc.returncode}: {proc.stderr[-1500:]}")
    return json.loads(out.read_text())


def paper_config(check: Check, shards: Path, epochs: int):
    """The ``paper`` recipe in bf16 on ``shards`` for ``epochs`` epochs, its step decay
    every ``epochs / 3`` (the recipe's three phases, 30 epochs / 10), no event files."""
    from bench_model import model_config

    from graspformer_jax.configs import get_recipe

    s, cfg = check.sizes, get_recipe("paper")
    return dataclasses.replace(
        cfg, model=dataclasses.replace(model_config(s.detector()), dtype="bfloat16"),
        data=dataclasses.replace(cfg.data, shards=str(shards), image_size=s.image_size,
                                 rotations=s.paper_rotations, batch_size=s.train_batch,
                                 eval_batch_size=s.paper_eval_batch),
        optim=dataclasses.replace(cfg.optim, decay_every_epochs=max(1.0, epochs / 3)),
        loop=dataclasses.replace(cfg.loop, epochs=epochs, log_every=10 ** 6,
                                 tensorboard=False, checkpoint_every=10 ** 9))


def planned_epochs(check: Check, budget: float, steps_per_epoch: int) -> int:
    """Epochs that fill the training share of ``budget`` at the bf16 step's measured speed
    (x 1.5 for the data path; the recipe's 30 when it was not measured)."""
    step = check.part("train_bfloat16")
    if step.get("status") != "ok":
        return 30
    compile_s = step.get("compile_s", 30.0)
    train_s = budget - 2.5 * compile_s - 20.0
    epochs = train_s / (1.5 * step["step_ms"] / 1e3) / steps_per_epoch
    return int(min(3000, max(3, epochs)))


def part_paper_run(check: Check, budget: float) -> dict:
    from graspformer_jax.data.prepare import prepare_cornell
    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
    from graspformer_jax.training import loop
    from graspformer_jax.training.ema import ema_params

    t0, s = time.perf_counter(), check.sizes
    shards = check.scratch / "paper_data"
    prep = prepare_cornell(EMBEDDED_CORNELL, shards, size=s.image_size,
                           rotations=s.paper_rotations, progress=False)
    n_train = prep["splits"]["train"]["num_samples"]
    epochs = planned_epochs(check, budget, max(1, n_train // s.train_batch))
    run = loop.setup(paper_config(check, shards, epochs), check.scratch / "paper_run",
                     log=lambda text: None)
    setup_s = time.perf_counter() - t0
    compile_guess = check.part("train_bfloat16").get("compile_s", 10.0)
    stop_at = t0 + budget - max(5.0, 0.8 * compile_guess)
    losses, diverged, t1 = [], None, time.perf_counter()
    try:
        while run.step < run.total and (len(losses) < s.paper_min_steps
                                        or (s.paper_fills_budget
                                            and time.perf_counter() < stop_at)):
            losses.append(loop.train_one_step(run)["loss"])
    except loop.TrainingDiverged as err:
        diverged = str(err)
    train_s = time.perf_counter() - t1
    try:
        t2 = time.perf_counter()
        evaluation = None if run.evaluate is None else run.evaluate(ema_params(run.state))
        eval_s = time.perf_counter() - t2
    finally:
        run.close()
    return {"prepare_s": round(prep["seconds"], 2), "setup_s": round(setup_s, 2),
            "train_images": prep["train_images"], "train_samples": n_train,
            "planned_epochs": epochs, "planned_steps": run.total, "steps": run.step,
            "train_s": round(train_s, 2), "eval_s": round(eval_s, 2),
            "images_per_s": len(losses) * s.train_batch / train_s if losses else None,
            "diverged": diverged, **loss_summary(losses),
            "evaluation": {k: v for k, v in (evaluation or {}).items()
                           if isinstance(v, (int, float))}}


def loss_summary(losses: list[float]) -> dict:
    """First and last tenth's mean loss, whether it fell, whether every loss was finite, and
    a 50-point curve."""
    if not losses:
        return {"loss_first": None, "loss_last": None, "loss_fell": None, "all_finite": None}
    w = max(1, len(losses) // 10)
    first, last = statistics.fmean(losses[:w]), statistics.fmean(losses[-w:])
    stride = max(1, len(losses) // 50)
    return {"loss_first": first, "loss_last": last, "loss_fell": last < first,
            "all_finite": all(math.isfinite(v) for v in losses),
            "loss_curve": [round(v, 4) for v in losses[::stride]]}


def ratios(check: Check) -> dict:
    """JAX / timm on the same device (> 1: JAX faster): the encoder's train step at batch 64
    in bf16, the encoder's forward at batch 1; and the whole detector beside timm's encoder."""
    jax_train = check.figure("jax_encoder.train_b64_bf16.images_per_s")
    jax_b1 = check.figure("jax_encoder.forward_b1.images_per_s")
    timm_train = check.figure("timm.train.images_per_s")
    timm_b1 = check.figure("timm.forward.images_per_s")
    detector = check.figure("train_bfloat16.images_per_s")
    bundle_b1 = check.figure("bundle.device_b1.fps")

    def over(a, b):
        return None if not a or not b else a / b

    return {"train_b64_bf16": over(jax_train, timm_train), "forward_b1": over(jax_b1, timm_b1),
            "detector_train_over_timm_encoder": over(detector, timm_train),
            "bundle_b1_over_timm_encoder": over(bundle_b1, timm_b1)}


def goals(check: Check) -> list[dict]:
    out = []
    for path, op, threshold, text in GOALS:
        value = check.figure(path) if not path.startswith("ratios.") else \
            check.results.get("ratios", {}).get(path.split(".", 1)[1])
        met = None if value is None else (value >= threshold if op == ">=" else value <= threshold)
        out.append({"goal": text, "figure": path, "value": value, "met": met})
    return out


# ----------------------------------------------------------------------------- the table


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


ROWS = (  # (part, figure path within the part, label)
    ("matmul", "bfloat16.tflops", "bf16 matmul TFLOP/s"),
    ("matmul", "float32.tflops", "fp32 matmul TFLOP/s"),
    ("train_bfloat16", "images_per_s", "paper step bf16, images/s"),
    ("train_bfloat16", "mfu", "paper step bf16, MFU (XLA FLOPs / bf16 matmul rate)"),
    ("train_bfloat16", "compile_s", "paper step bf16, compile s"),
    ("train_bfloat16", "peak_device_bytes", "paper step bf16, peak device bytes"),
    ("train_float32", "images_per_s", "paper step fp32, images/s"),
    ("train_float32", "mfu", "paper step fp32, MFU (XLA FLOPs / fp32 matmul rate)"),
    ("train_float32", "compile_s", "paper step fp32, compile s"),
    ("train_float32", "peak_device_bytes", "paper step fp32, peak device bytes (so far)"),
    ("bundle", "device_b1.median_ms", "bundle batch 1, median ms"),
    ("bundle", "device_b1.p99_ms", "bundle batch 1, p99 ms"),
    ("bundle", "device_b1.fps", f"bundle batch 1, FPS (paper: {PAPER_FPS})"),
    ("bundle", "device_b32.images_per_s", "bundle batch 32, images/s"),
    ("bundle", "predictor_b1.median_ms", "Predictor.run_batch batch 1, median ms"),
    ("jax_encoder", "train_b64_bf16.images_per_s", "JAX encoder train b64 bf16, images/s"),
    ("jax_encoder", "forward_b1.median_ms", "JAX encoder forward b1, ms"),
    ("timm", "train.images_per_s", "timm encoder train b64 AMP bf16, images/s"),
    ("timm", "forward.median_ms", "timm encoder forward b1, ms"),
    ("paper_run", "steps", "paper run bf16: steps"),
    ("paper_run", "loss_first", "paper run: loss, first tenth"),
    ("paper_run", "loss_last", "paper run: loss, last tenth"),
    ("paper_run", "all_finite", "paper run: every loss finite"),
    ("paper_run", "evaluation.accuracy", "paper run: val accuracy (top-1)"),
)


def markdown(results: dict) -> str:
    parts = results["parts"]
    env = parts.get("environment", {})
    devices = ", ".join(d["kind"] for d in env.get("devices", [])) or "?"
    lines = [f"# Device check ({'smoke, CPU sizes' if results['smoke'] else 'full'})", "",
             f"<!-- {results['command']} at {results['utc_start']} -->", "",
             f"Devices: {devices}; backend {env.get('backend', '?')}; "
             f"{', '.join(f'{k} {v}' for k, v in env.get('versions', {}).items())}.", "",
             "| part | status | seconds |", "|---|---|---|"]
    for name in PARTS:
        p = parts.get(name, {})
        why = p.get("reason") or p.get("error", "")
        lines.append(f"| {name} | {p.get('status', 'not run')}{': ' + why[:120] if why else ''}"
                     f" | {_fmt(p.get('seconds'))} |")
    lines += ["", "| figure | value |", "|---|---|"]
    for part, path, label in ROWS:
        node = parts.get(part, {})
        for key in path.split("."):
            node = node.get(key) if isinstance(node, dict) else None
        lines.append(f"| {label} | {_fmt(node)} |")
    lines += ["", "| JAX / timm (same device) | value |", "|---|---|"]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in results.get("ratios", {}).items()]
    lines += ["", "| goal | value | met |", "|---|---|---|"]
    lines += [f"| {g['goal']} | {_fmt(g['value'])} | {_fmt(g['met'])} |"
              for g in results.get("goals", [])]
    if results.get("stopped"):
        lines += ["", f"**Stopped early**: {results['stopped']}."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- main


RUNNERS = {"environment": part_environment, "matmul": part_matmul,
           "train_bfloat16": part_train("bfloat16"), "train_float32": part_train("float32"),
           "bundle": part_bundle, "jax_encoder": part_jax_encoder, "timm": part_timm,
           "paper_run": part_paper_run}


def start_watchdog(check: Check) -> threading.Timer:
    """A timer that calls ``check.on_deadline`` when the run's budget is spent."""
    watchdog = threading.Timer(max(1.0, check.left()), check.on_deadline)
    watchdog.daemon = True
    watchdog.start()
    return watchdog


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python benchmarks/device_check.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true",
                   help="tiny sizes and budgets for the CPU (default: the full check)")
    p.add_argument("--out", type=Path, default=HERE / "results",
                   help="folder for device_check.json and .md (default benchmarks/results)")
    p.add_argument("--budget", type=float, default=None,
                   help="seconds for the whole run (default 470, --smoke 900)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS),
                   help="parts to run, in the fixed order (default: all)")
    p.add_argument("--torch-python", default=sys.executable,
                   help="the interpreter with torch and timm (default: this one)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sizes = SMOKE if args.smoke else Sizes()
    if args.budget is not None:
        sizes = dataclasses.replace(sizes, total_s=args.budget)
    # JAX takes this share of GPU memory when it starts; the rest is timm's (its own process)
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.6")
    check = Check(sizes, args.out, args.smoke, args.torch_python)
    watchdog = start_watchdog(check)
    for name in PARTS:
        if name in args.parts:
            check.run(name, RUNNERS[name])
    watchdog.cancel()
    shutil.rmtree(check.scratch, ignore_errors=True)  # the bundle, shards and run folder
    check.results["complete"] = True
    check.write()
    print(markdown(check.results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
