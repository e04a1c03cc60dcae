"""timm's Swin-T as the reference users would otherwise run: a benchmark worker, and a profile.

Runs in its own virtual environment (torch and timm are not dependencies of the package)::

    python3 -m venv /work/venv-torch
    /work/venv-torch/bin/pip install torch==2.14.1 torchvision==0.29.1 timm numpy

Model: ``timm.create_model("swin_tiny_patch4_window7_224", features_only=True,
out_indices=(1, 2, 3), drop_path_rate=0.2)`` (random init; the stride 8/16/32 maps, NHWC), the
same network as ``SwinEncoder(swin_config("swin_t"))``. Cases (the same as the JAX worker's
``encoder_*`` cases in ``jax_cases.py``):

* ``encoder_forward_b1`` / ``encoder_forward_b8``: ``model.eval()`` under ``inference_mode``;
* ``encoder_train_b8``: ``model.train()`` (stochastic depth on), loss = sum over the three maps
  of ``mean(x**2)``, ``backward()``, SGD momentum 0.9 (``torch.optim.SGD``, lr 1e-3).

Inputs: ``numpy.random.default_rng(0).normal`` images (B, 224, 224, 3), as the JAX side,
transposed to NCHW. Threads: ``torch.set_num_threads(--threads)`` (the driver passes the JAX
side's thread count). ``--compile`` wraps the model in ``torch.compile`` (inductor, default
mode); the optimiser step stays eager.

Usage: started by ``bench_model.py`` as a worker (``--serve``, JSON lines on stdin/stdout, see
``alternate.py``), ``--profile OUT.json`` for a ``torch.profiler`` table of the train step, or
``--device-check OUT.json`` (started by ``device_check.py``): on ``--device`` (cuda or cpu) the
train step at ``--train-batch`` under AMP bf16 and the forward at ``--forward-batch`` in
float32 (TF32 matmuls allowed, as XLA does on GPUs), each timed for ``--budget`` seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import timm
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from alternate import Case, serve  # noqa: E402
from common import time_budgeted, write_atomic  # noqa: E402

MODEL = "swin_tiny_patch4_window7_224"
SIZE = 224


def build_model(compile_model: bool):
    model = timm.create_model(MODEL, pretrained=False, features_only=True, out_indices=(1, 2, 3),
                              drop_path_rate=0.2)
    return (torch.compile(model) if compile_model else model), model


def images(batch: int) -> torch.Tensor:
    x = np.random.default_rng(0).normal(size=(batch, SIZE, SIZE, 3)).astype(np.float32)
    return torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()


def forward_case(batch: int, compile_model: bool) -> Case:
    model, plain = build_model(compile_model)
    plain.eval()
    x = images(batch)

    def call():
        with torch.inference_mode():
            model(x)

    return Case(call, {"params": sum(p.numel() for p in plain.parameters())})


def train_case(batch: int, compile_model: bool) -> Case:
    model, plain = build_model(compile_model)
    plain.train()
    opt = torch.optim.SGD(plain.parameters(), lr=1e-3, momentum=0.9)
    x = images(batch)

    def call():
        opt.zero_grad(set_to_none=True)
        loss = sum(o.square().mean() for o in model(x))
        loss.backward()
        opt.step()

    return Case(call, {"params": sum(p.numel() for p in plain.parameters())})


def builders(compile_model: bool) -> dict:
    return {
        "encoder_forward_b1": lambda: forward_case(1, compile_model),
        "encoder_forward_b8": lambda: forward_case(8, compile_model),
        "encoder_train_b8": lambda: train_case(8, compile_model),
    }


def info(compile_model: bool) -> dict:
    return {"framework": "torch", "torch": torch.__version__, "timm": timm.__version__,
            "threads": torch.get_num_threads(), "compiled": compile_model, "model": MODEL}


def profile(out: str, calls: int) -> None:
    """torch.profiler table of ``calls`` eager train steps: self CPU time per (phase, aten op),
    phase = forward / backward / update (the optimiser step), from record_function ranges."""
    from torch.profiler import ProfilerActivity, record_function
    from torch.profiler import profile as torch_profile

    model, plain = build_model(False)
    plain.train()
    opt = torch.optim.SGD(plain.parameters(), lr=1e-3, momentum=0.9)
    x = images(8)

    def step():
        opt.zero_grad(set_to_none=True)
        with record_function("phase::forward"):
            loss = sum(o.square().mean() for o in model(x))
        with record_function("phase::backward"):
            loss.backward()
        with record_function("phase::update"):
            opt.step()

    for _ in range(2):
        step()
    start = time.perf_counter()
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            step()
    wall = (time.perf_counter() - start) / calls
    totals: dict[tuple[str, str], list] = {}
    for event in prof.events():
        if not event.name.startswith("aten::"):
            continue
        parent, phase = event.cpu_parent, "other"
        while parent is not None:
            if parent.name.startswith("phase::"):
                phase = parent.name.split("::", 1)[1]
                break
            parent = parent.cpu_parent
        entry = totals.setdefault((phase, event.name), [0, 0.0])
        entry[0] += 1
        entry[1] += event.self_cpu_time_total
    rows = [{"direction": phase, "op": op, "calls": n // calls,
             "self_cpu_ms": us / 1e3 / calls} for (phase, op), (n, us) in totals.items()]
    rows.sort(key=lambda r: -r["self_cpu_ms"])
    result = {"wall_ms_per_call": wall * 1e3, "calls": calls, **info(False),
              "load_average": [round(x, 2) for x in os.getloadavg()], "ops": rows}
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=1)
    os.replace(tmp, out)


def _synchronizer(device: torch.device):
    """A ``block`` for ``time_budgeted``: waits for the device's queued kernels."""
    if device.type == "cuda":
        return lambda _: torch.cuda.synchronize(device)
    return lambda _: None


def device_train_step(device: torch.device, batch: int, budget_s: float, max_calls: int) -> dict:
    """The encoder train step (toy loss, SGD momentum) under AMP bf16 on ``device``."""
    model, _ = build_model(False)
    model = model.to(device).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)
    x = images(batch).to(device)

    def call():
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss = sum(o.float().square().mean() for o in model(x))
        loss.backward()
        opt.step()

    timing = time_budgeted(call, budget_s=budget_s, max_calls=max_calls,
                           block=_synchronizer(device))
    return {"batch": batch, "precision": "amp_bfloat16",
            "images_per_s": batch / timing["median_s"], **timing}


def device_forward(device: torch.device, batch: int, budget_s: float, max_calls: int) -> dict:
    """The encoder forward in float32 (``inference_mode``, eval) on ``device``."""
    model, _ = build_model(False)
    model = model.to(device).eval()
    x = images(batch).to(device)

    def call():
        with torch.inference_mode():
            return model(x)

    timing = time_budgeted(call, budget_s=budget_s, max_calls=max_calls,
                           block=_synchronizer(device))
    return {"batch": batch, "precision": "float32 (tf32 matmuls allowed)",
            "images_per_s": batch / timing["median_s"], **timing}


def device_check(out: str, device_name: str, train_batch: int, forward_batch: int,
                 budget_s: float, max_calls: int) -> None:
    """timm's figures for ``device_check.py``, written to ``out`` as JSON."""
    device = torch.device(device_name)
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    result = {**info(False), "device": device_name,
              "device_name": (torch.cuda.get_device_name(device) if device.type == "cuda"
                              else "cpu")}
    result["train"] = device_train_step(device, train_batch, budget_s / 2, max_calls)
    result["forward"] = device_forward(device, forward_batch, budget_s / 2, max_calls)
    if device.type == "cuda":
        result["peak_memory_bytes"] = int(torch.cuda.max_memory_allocated(device))
    write_atomic(Path(out), json.dumps(result, indent=1) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--compile", action="store_true", help="torch.compile the model")
    parser.add_argument("--serve", action="store_true", help="run as a benchmark worker")
    parser.add_argument("--profile", metavar="OUT_JSON", help="profile the eager train step")
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--device-check", metavar="OUT_JSON",
                        help="time the device check's cases and write them here")
    parser.add_argument("--device", default="cuda", help="--device-check: torch device (cuda)")
    parser.add_argument("--train-batch", type=int, default=64, help="--device-check: 64")
    parser.add_argument("--forward-batch", type=int, default=1, help="--device-check: 1")
    parser.add_argument("--budget", type=float, default=40.0,
                        help="--device-check: seconds for both cases (40)")
    parser.add_argument("--max-calls", type=int, default=200,
                        help="--device-check: timed calls per case at most (200)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.device_check:
        device_check(args.device_check, args.device, args.train_batch, args.forward_batch,
                     args.budget, args.max_calls)
    elif args.profile:
        profile(args.profile, args.calls)
    elif args.serve:
        serve(builders(args.compile), lambda: info(args.compile))
    else:
        parser.error("give --serve, --profile OUT_JSON or --device-check OUT_JSON")


if __name__ == "__main__":
    main()
