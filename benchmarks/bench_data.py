"""Data pipeline benchmark: shard writer (source images/s) and ShardIterator (batches/s).

Run: ``python benchmarks/bench_data.py [--src DIR] [--batches N]``. Writes
``benchmarks/results/data.json`` and ``benchmarks/results/data.md``. The writer runs the full
``prepare_cornell`` (read PNG, crop, resize to 224, 18 rotations, write + fsync + sha256); the
iterator reads the written train set at batch 64, 224x224, with and without augmentation.
The ratio column compares the iterator's samples/s with what a CPU training step consumes
(batch 8 in 0.3 s, the fast end of the 0.3-1 s range, i.e. 26.7 samples/s).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

try:  # the shared benchmark helpers (benchmarks/common.py)
    from common import load_average, machine_info, markdown_table, write_results  # noqa: E402
except ImportError:  # a minimal stand-in so this script also runs on its own
    import json
    import os
    import platform

    def load_average() -> list[float]:
        return [round(x, 2) for x in os.getloadavg()]

    def machine_info() -> dict:
        return {"cpus": os.cpu_count(), "python": platform.python_version()}

    def markdown_table(rows, columns) -> str:
        lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        lines += ["| " + " | ".join("" if r.get(c) is None else str(r.get(c))
                                    for c in columns) + " |" for r in rows]
        return "\n".join(lines) + "\n"

    def write_results(name: str, payload: dict, table: str, results_dir: Path) -> Path:
        results_dir.mkdir(parents=True, exist_ok=True)
        for suffix, text in ((".json", json.dumps(payload, indent=2) + "\n"), (".md", table)):
            tmp = results_dir / f".{name}{suffix}.tmp"
            tmp.write_text(text)
            os.replace(tmp, results_dir / f"{name}{suffix}")
        return results_dir / f"{name}.json"

from graspformer_jax.configs import Augment  # noqa: E402
from graspformer_jax.data.iterator import ShardIterator  # noqa: E402
from graspformer_jax.data.prepare import prepare_cornell  # noqa: E402
from graspformer_jax.data.readers import cornell  # noqa: E402

SHARED = HERE.parents[1] / "shared" / "data" / "cornell_sample"
TRAIN_SAMPLES_PER_S = 8 / 0.3  # the fastest CPU train step we expect: batch 8 in 0.3 s


def bench_writer(src: Path, out: Path) -> dict:
    start = time.perf_counter()
    report = prepare_cornell(src, out, size=224, rotations=18, progress=False, rebuild=True)
    seconds = time.perf_counter() - start
    images = report["train_images"] + report["val_images"]
    samples = sum(s["num_samples"] for s in report["splits"].values() if s)
    return {"source_images": images, "samples_written": samples, "seconds": round(seconds, 3),
            "source_images_per_s": round(images / seconds, 2),
            "samples_per_s": round(samples / seconds, 1)}


def bench_iterator(path: Path, *, augment, prefetch: int, batches: int) -> dict:
    it = ShardIterator(path, 64, seed=0, augment=augment, prefetch=prefetch)
    for _ in range(3):  # warm-up: page cache, thread start
        next(it)
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(it)
    seconds = time.perf_counter() - start
    it.close()
    assert batch["image"].shape == (64, 224, 224, 3)
    rate = batches / seconds
    return {"augment": augment is not None, "prefetch": prefetch, "batch_size": 64,
            "batches": batches, "seconds": round(seconds, 3), "batches_per_s": round(rate, 2),
            "samples_per_s": round(rate * 64, 1),
            "x_training_consumption": round(rate * 64 / TRAIN_SAMPLES_PER_S, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, default=SHARED if SHARED.is_dir() else
                   cornell.EMBEDDED_CORNELL)
    p.add_argument("--batches", type=int, default=60)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_data_"))
    try:
        writer = bench_writer(args.src, tmp)
        iterators = [bench_iterator(tmp / "train", augment=aug, prefetch=pf,
                                    batches=args.batches)
                     for aug, pf in ((None, 2), (None, 0), (Augment(), 2), (Augment(), 0))]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    payload = {"machine": machine_info(), "load_average": load_average(), "src": str(args.src),
               "writer": writer, "iterator": iterators,
               "training_consumption_samples_per_s": round(TRAIN_SAMPLES_PER_S, 1)}
    rows = [{"stage": "writer", "setting": f"{writer['source_images']} Cornell images -> "
             f"{writer['samples_written']} samples (224, 18 rotations)",
             "rate": f"{writer['source_images_per_s']} source img/s",
             "samples/s": writer["samples_per_s"], "x training": None}]
    for r in iterators:
        rows.append({"stage": "iterator", "setting": f"batch 64, augment="
                     f"{'on' if r['augment'] else 'off'}, prefetch={r['prefetch']}",
                     "rate": f"{r['batches_per_s']} batches/s", "samples/s": r["samples_per_s"],
                     "x training": r["x_training_consumption"]})
    table = "# Data pipeline benchmark\n\n" + markdown_table(
        rows, ["stage", "setting", "rate", "samples/s", "x training"]) + (
        f"\n`x training` = iterator samples/s over {TRAIN_SAMPLES_PER_S:.1f} samples/s (a CPU "
        f"train step of batch 8 in 0.3 s). Load average {payload['load_average']}.\n")
    write_results("data", payload, table, args.out)
    print(table)


if __name__ == "__main__":
    main()
