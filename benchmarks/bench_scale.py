"""The data path at the real datasets' sizes: synthetic Cornell (885 images) and VMRD (4,683) in
their real formats, prepared with 1 and 2 worker processes, iterated, and set against what an
accelerator consumes.

    python benchmarks/bench_scale.py            # full size: ~20 GB of scratch disk, ~25 min here
    python benchmarks/bench_scale.py --quick    # 40 + 60 images, a few minutes

Steps (the scratch folder ``--work`` keeps the generated sources between runs):

1. ``synthetic_data.py`` writes the sources (timed once, reused when present).
2. ``data_prep`` (``python -m data_prep.cornell`` / ``vmrd``, 224 px, 18 rotations, the real
   offline format) in a fresh process with ``--workers 1`` and ``--workers 2``: wall time,
   source images/s, disk, peak RSS of its largest process (``/usr/bin/time``), and whether
   the two outputs are the same bytes (every shard file's sha256 in the manifests). Also the
   one-rotation sets that the online-rotation mode reads.
3. The iterator (``ShardIterator``, batch 64) over each train set in a fresh process:
   augmentation off and on, and online rotation (``rotations=18`` over the one-rotation set):
   time to the first batch (the checksums verified on opening, as training does), samples/s
   of one process, its peak RSS; then two processes at once, each reading its share
   (``process_index`` 0 and 1 of 2, one full epoch without dropping), and whether the shares
   are disjoint and together every sample once.
4. The projection: images/s that one H100 and an 8-chip host consume in the ``paper`` train
   step (from ``results/device_check.json`` when a full device check wrote it, else from
   the step's FLOPs, XLA's cost analysis, at 40 % of the H100's 989 dense bf16 TFLOP/s),
   against what one iterator process (one core) delivers; and the disk the offline
   18-rotation format needs for full Jacquard (54k images) and VMRD.

Writes ``results/scale.json`` and ``scale.md`` (``--quick``: ``scale_quick.*``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]

from common import load_average, machine_info, markdown_table, peak_rss_of, write_results  # noqa: E402, I001

import synthetic_data  # noqa: E402

H100_BF16_TFLOPS = 989.0  # dense bf16, SXM (NVIDIA's datasheet)
ASSUMED_MFU = 0.40
CHIPS_PER_HOST = 8
JACQUARD_IMAGES = 54_000
BATCH = 64


# ----------------------------------------------------------------------------- preparation


def source_counts(quick: bool, images: int | None) -> dict:
    """Images to generate: the real counts, ``--quick``'s, or ``--images`` of each set (VMRD
    split 5 : 1 into trainval and test)."""
    if images is not None:
        return {"cornell": images, "trainval": images - max(1, images // 6),
                "test": max(1, images // 6)}
    if quick:
        return {"cornell": 40, "trainval": 50, "test": 10}
    return {"cornell": synthetic_data.CORNELL_IMAGES, "trainval": synthetic_data.VMRD_TRAINVAL,
            "test": synthetic_data.VMRD_TEST}


def generate(work: Path, counts: dict) -> dict:
    """The synthetic sources under ``work/src`` (made once per size; a marker says they are
    complete)."""
    src = work / "src"
    marker = src / ("complete-" + "-".join(str(v) for v in counts.values()))
    if marker.exists():
        return json.loads(marker.read_text())
    shutil.rmtree(src, ignore_errors=True)
    t0 = time.perf_counter()
    synthetic_data.make_cornell(src / "cornell", counts["cornell"])
    synthetic_data.make_vmrd(src / "vmrd", counts["trainval"], counts["test"])
    info = {"counts": counts, "seconds": round(time.perf_counter() - t0, 1),
            "bytes": folder_bytes(src)}
    marker.write_text(json.dumps(info))
    return info


def folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def shard_digests(out: Path) -> dict:
    """{split/file: sha256} of every shard file listed in the sets' manifests."""
    digests = {}
    for split in ("train", "val"):
        manifest = out / split / "manifest.json"
        if manifest.exists():
            for shard in json.loads(manifest.read_text())["shards"]:
                for info in shard["files"].values():
                    digests[f"{split}/{info['file']}"] = info["sha256"]
    return digests


def prepare(dataset: str, src: Path, out: Path, workers: int, rotations: int) -> dict:
    """One ``data_prep`` run in a fresh process: wall time, rates, disk, peak RSS."""
    shutil.rmtree(out, ignore_errors=True)
    report = out.with_suffix(".report.json")
    command = [sys.executable, "-m", f"data_prep.{dataset}", "--src", str(src), "--out",
               str(out), "--size", "224", "--rotations", str(rotations), "--workers",
               str(workers), "--quiet", "--report-json", str(report)]
    t0 = time.perf_counter()
    run = peak_rss_of(command, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=7200)
    seconds = time.perf_counter() - t0
    if run["returncode"] != 0:
        raise RuntimeError(f"{' '.join(command)} failed: {run['stderr_tail']}")
    r = json.loads(report.read_text())
    images = r["train_images"] + r["val_images"]
    samples = sum(s["num_samples"] for s in r["splits"].values() if s)
    return {"dataset": dataset, "workers": workers, "rotations": rotations,
            "source_images": images, "samples": samples, "seconds": round(seconds, 1),
            "images_per_s": images / seconds, "samples_per_s": samples / seconds,
            "disk_bytes": folder_bytes(out), "train_samples": r["splits"]["train"]["num_samples"],
            "peak_rss_mib": run["max_rss_mib"]}


def prepare_all(work: Path) -> tuple[list[dict], dict]:
    """Each dataset with 1 and 2 workers (18 rotations) and once with 1 rotation (2 workers);
    returns the rows and ``{dataset: same bytes with 1 and 2 workers}``."""
    rows, identical = [], {}
    for dataset in ("cornell", "vmrd"):
        src = work / "src" / dataset
        one = prepare(dataset, src, work / f"{dataset}_w1", 1, 18)
        two = prepare(dataset, src, work / f"{dataset}_w2", 2, 18)
        digests = shard_digests(work / f"{dataset}_w1")
        identical[dataset] = bool(digests) and digests == shard_digests(work / f"{dataset}_w2")
        two["speedup_vs_1"] = one["seconds"] / two["seconds"]
        shutil.rmtree(work / f"{dataset}_w1")  # the same bytes as _w2: keep one
        rows += [one, two, prepare(dataset, src, work / f"{dataset}_r1", 2, 1)]
        for row in rows[-3:]:
            print(f"prepare {dataset} workers={row['workers']} rotations={row['rotations']}: "
                  f"{row['seconds']} s, {row['images_per_s']:.1f} img/s", flush=True)
    return rows, identical


# ----------------------------------------------------------------------------- iteration


def iterate(args) -> None:
    """(In a fresh process) time one iterator over ``args.iterate``; JSON to ``args.report``."""
    import numpy as np

    from graspformer_jax.configs import Augment
    from graspformer_jax.data.iterator import ShardIterator

    t0 = time.perf_counter()
    it = ShardIterator(args.iterate, BATCH, seed=0, augment=Augment() if args.augment else None,
                       process_index=args.process_index, process_count=args.process_count,
                       drop_remainder=not args.full_epoch, rotations=args.rotations,
                       epochs=1 if args.full_epoch else None)
    batch = next(it)
    first = time.perf_counter() - t0
    seen = [batch["index"][batch["valid"]]]
    t1, n = time.perf_counter(), 0
    for batch in it:
        seen.append(batch["index"][batch["valid"]])
        n += 1
        if not args.full_epoch and n >= args.batches:
            break
    seconds = time.perf_counter() - t1
    it.close()
    if args.indices:
        np.save(args.indices, np.concatenate(seen))
    result = {"first_batch_s": first, "batches": n, "seconds": seconds,
              "samples_per_s": n * BATCH / seconds if n else None,
              "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
              "samples_in_set": it.shards.num_samples * args.rotations}
    Path(args.report).write_text(json.dumps(result))


def iterator_command(folder: Path, report: Path, **options) -> list[str]:
    command = [sys.executable, str(Path(__file__).resolve()), "--iterate", str(folder),
               "--report", str(report)]
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            command.append(flag)
        elif value not in (False, None):
            command += [flag, str(value)]
    return command


def iterate_one(folder: Path, report: Path, **options) -> dict:
    subprocess.run(iterator_command(folder, report, **options), check=True, timeout=3600)
    return json.loads(report.read_text())


def shares(folder: Path, work: Path, rotations: int) -> dict:
    """Two processes at once over one epoch, each its own share: rates, disjoint, complete."""
    import numpy as np

    procs, reports, files = [], [], []
    for p in range(2):
        reports.append(work / f"share{p}.json")
        files.append(work / f"share{p}.npy")
        procs.append(subprocess.Popen(iterator_command(
            folder, reports[-1], process_index=p, process_count=2, full_epoch=True,
            indices=files[-1], rotations=rotations)))
    for proc in procs:
        if proc.wait(timeout=3600) != 0:
            raise RuntimeError(f"an iterator process exited {proc.returncode}")
    got = [np.load(f) for f in files]
    results = [json.loads(r.read_text()) for r in reports]
    n = results[0]["samples_in_set"]
    union = np.concatenate(got)
    return {"samples_per_s_each": [r["samples_per_s"] for r in results],
            "disjoint": len(np.intersect1d(got[0], got[1])) == 0,
            "complete": len(union) == n and np.array_equal(np.sort(union), np.arange(n))}


def iterate_all(work: Path, batches: int) -> list[dict]:
    rows = []
    for dataset in ("cornell", "vmrd"):
        offline, online = work / f"{dataset}_w2" / "train", work / f"{dataset}_r1" / "train"
        for label, folder, options in (
                ("offline, augment off", offline, {}),
                ("offline, augment on", offline, {"augment": True}),
                ("online rotation x18, augment off", online, {"rotations": 18})):
            r = iterate_one(folder, work / "it.json", batches=batches, **options)
            rows.append({"dataset": dataset, "setting": label, **r})
            print(f"iterate {dataset} {label}: {r['samples_per_s']:.0f} samples/s", flush=True)
        rows.append({"dataset": dataset, "setting": "2 processes, one share each",
                     **shares(offline, work, 1)})
    return rows


# ----------------------------------------------------------------------------- projection


def step_flops_per_image() -> tuple[float, str]:
    """The ``paper`` train step's FLOPs per image: XLA's cost analysis of the swin_t step at
    batch 8 in bf16, lowered on abstract shapes (nothing is initialised or compiled)."""
    import dataclasses

    import jax
    from bench_model import model_config, synthetic_batch

    from graspformer_jax.configs import get_recipe
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.optim import optimizer_at
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step

    recipe = get_recipe("paper")
    model = GraspDetector(dataclasses.replace(model_config("swin_t"), dtype="bfloat16"))
    optimizer = optimizer_at(recipe.optim)
    step = make_train_step(model, optimizer, recipe.objective)
    state = jax.eval_shape(lambda: create_train_state(model, optimizer(0.0),
                                                      jax.random.PRNGKey(0), 224))
    lowered = jax.jit(lambda st, b, r: step(st, b, r, recipe.optim.lr)).lower(
        state, synthetic_batch(8, 224), jax.random.PRNGKey(1))
    analysis = lowered.cost_analysis()
    if isinstance(analysis, list):
        analysis = analysis[0]
    return float(analysis["flops"]) / 8, "XLA cost analysis of the lowered step (batch 8)"


def consumption() -> dict:
    """Images/s one H100 consumes in the paper train step: measured when a full device check
    ran, else FLOPs at 40 % MFU."""
    path = HERE / "results" / "device_check.json"
    if path.exists():
        check = json.loads(path.read_text())
        step = check.get("parts", {}).get("train_bfloat16", {})
        if not check.get("smoke") and step.get("status") == "ok":
            kind = check["parts"]["environment"]["devices"][0]["kind"]
            return {"images_per_s": step["images_per_s"], "source": f"device check on {kind}"}
    flops, how = step_flops_per_image()
    rate = H100_BF16_TFLOPS * 1e12 * ASSUMED_MFU
    return {"images_per_s": rate / flops, "flops_per_image": flops,
            "source": f"{flops / 1e9:.1f} GFLOP/image ({how}) at {ASSUMED_MFU:.0%} of "
                      f"{H100_BF16_TFLOPS:.0f} TFLOP/s"}


def projection(iterator_rows: list[dict], consumer: dict) -> list[dict]:
    """Per dataset and iterator setting: cores (one iterator process each) that one H100 and
    an 8-chip host need, and with the 3x margin of the goal."""
    need = consumer["images_per_s"]
    rows = []
    for r in iterator_rows:
        rate = r.get("samples_per_s")
        if not rate:
            continue
        rows.append({"dataset": r["dataset"], "setting": r["setting"],
                     "per_core_samples_per_s": rate, "h100_images_per_s": need,
                     "cores_per_h100": need / rate, "cores_per_h100_x3": 3 * need / rate,
                     "cores_per_8_chip_host_x3": CHIPS_PER_HOST * 3 * need / rate})
    return rows


def disk_table(prep_rows: list[dict]) -> list[dict]:
    """Bytes per stored sample (measured) -> the offline 18-rotation format and the
    one-rotation set of the online mode, for full Jacquard and VMRD (80 / 20 split)."""
    rows = []
    for r in prep_rows:
        if r["workers"] != 2:
            continue
        per_sample = r["disk_bytes"] / r["samples"]
        train = {"jacquard": 0.8 * JACQUARD_IMAGES, "vmrd": synthetic_data.VMRD_TRAINVAL,
                 "cornell": 0.8 * synthetic_data.CORNELL_IMAGES}
        images = {"jacquard": JACQUARD_IMAGES, "cornell": synthetic_data.CORNELL_IMAGES,
                  "vmrd": synthetic_data.VMRD_TRAINVAL + synthetic_data.VMRD_TEST}
        for name in ((r["dataset"], "jacquard") if r["dataset"] == "cornell" else ("vmrd",)):
            samples = train[name] * r["rotations"] + (images[name] - train[name])
            rows.append({"dataset": name, "rotations_stored": r["rotations"],
                         "bytes_per_sample": per_sample, "samples": int(samples),
                         "gib": samples * per_sample / 2**30,
                         "measured_on": f"synthetic {r['dataset']}"})
    return rows


# ----------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python benchmarks/bench_scale.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="40 Cornell and 60 VMRD images (default: the real 885 and 4,683)")
    p.add_argument("--images", type=int, default=None,
                   help="N Cornell and N VMRD images instead (the test suite's size)")
    p.add_argument("--work", type=Path, default=None,
                   help="scratch folder (default /tmp/bench_scale[_quick]); sources are kept")
    p.add_argument("--out", type=Path, default=HERE / "results",
                   help="results folder (default benchmarks/results)")
    p.add_argument("--batches", type=int, default=None,
                   help="timed batches per iterator run (default 150, --quick 8)")
    p.add_argument("--no-projection", action="store_true",
                   help="skip the FLOP count of the projection (it traces Swin-T)")
    # the iterator worker (started by this script)
    for flag in ("--iterate", "--report", "--indices"):
        p.add_argument(flag, default=None, help=argparse.SUPPRESS)
    p.add_argument("--augment", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--full-epoch", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--rotations", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--process-index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--process-count", type=int, default=1, help=argparse.SUPPRESS)
    return p


def tables(payload: dict) -> str:
    prep = markdown_table(payload["prepare"], ["dataset", "workers", "rotations", "source_images",
                                               "samples", "seconds", "images_per_s",
                                               "speedup_vs_1", "disk_bytes", "peak_rss_mib"])
    it = markdown_table(payload["iterator"], ["dataset", "setting", "first_batch_s",
                                              "samples_per_s", "samples_per_s_each",
                                              "peak_rss_mib", "disjoint", "complete"])
    proj = markdown_table(payload["projection"], ["dataset", "setting", "per_core_samples_per_s",
                                                  "h100_images_per_s", "cores_per_h100",
                                                  "cores_per_h100_x3",
                                                  "cores_per_8_chip_host_x3"])
    disk = markdown_table(payload["disk"], ["dataset", "rotations_stored", "bytes_per_sample",
                                            "samples", "gib", "measured_on"])
    consumer = payload["consumer"]
    return (f"# Data at full scale{' (quick sizes)' if payload['quick'] else ''}\n\n"
            f"Load average before / after: {payload['load_average_before']} / "
            f"{payload['load_average_after']} ({os.cpu_count()} cores; rates and the 1-vs-2-worker "
            "speed-up mean something only on a quiet machine).\n\n"
            f"## data_prep (1 vs 2 workers; same bytes: {payload['identical']})\n\n{prep}\n"
            f"## Iterator (batch {BATCH}, one process unless stated)\n\n{it}\n"
            f"## Projection (consumer: {consumer['images_per_s']:.0f} images/s per H100, "
            f"{consumer['source']})\n\n{proj}\n## Disk\n\n{disk}")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.iterate:
        iterate(args)
        return 0
    work = args.work or Path(f"/tmp/bench_scale{'_quick' if args.quick else ''}")
    work.mkdir(parents=True, exist_ok=True)
    load_before = load_average()
    sources = generate(work, source_counts(args.quick, args.images))
    prep, identical = prepare_all(work)
    iterator_rows = iterate_all(work, args.batches or (8 if args.quick else 150))
    consumer = ({"images_per_s": math.nan, "source": "not computed (--no-projection)"}
                if args.no_projection else consumption())
    quick = args.quick or args.images is not None
    payload = {"quick": quick, "machine": machine_info(), "load_average_before": load_before,
               "load_average_after": load_average(), "sources": sources, "prepare": prep,
               "identical": identical, "iterator": iterator_rows, "consumer": consumer,
               "projection": projection(iterator_rows, consumer), "disk": disk_table(prep)}
    table = tables(payload)
    write_results("scale_quick" if quick else "scale", payload, table, args.out)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
