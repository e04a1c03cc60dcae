"""Sweep training runs over a grid (or a list) of config values, e.g. the loss weights
omega, beta, lambda, gamma (``objective.box_weight``, ``angle_weight``, ``class_weight``,
``conf_weight``) or any other ``--set`` key.

    python -m experiments.sweep --recipe default --out runs/sweep_weights \\
        --grid objective.box_weight=0.05,0.1 --grid objective.conf_weight=1,2 \\
        --set loop.epochs=4
    python -m experiments.sweep --point "objective.box_weight=0.05;objective.angle_weight=0.5" \\
        --point "objective.box_weight=0.1;objective.angle_weight=0.25" --out runs/sweep_list

``--grid KEY=V1,V2,...`` takes the cartesian product of all grids (values split at ``|``
instead when one holds a comma, e.g. tuples: ``model.encoder.depths=1,1,1,1|2,2,2,2``);
``--point "K=V;K=V"`` adds one explicit run (grids and points do not mix). Each run gets its
own work directory ``<out>/runs/<NNN>-<name>`` and its own seed (``loop.seed = --seed + NNN``
unless ``loop.seed`` is swept). Runs go one after the other. Re-running the same command skips
finished runs, resumes an interrupted one from its last checkpoint (or redoes it when it had
none) and rewrites ``<out>/results.csv``, ``results.md`` and ``results.png`` (final and best
validation accuracy, final loss terms, time) after every run.
"""

from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import logging
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from graspformer_jax import configs as config_lib
from graspformer_jax.cli import command
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.training.logging import TRAIN_TERMS as LOSS_TERMS
from graspformer_jax.training.rundir import CONFIG_FILE
from graspformer_jax.training.rundir import DIVERGED_FILE as DIVERGED_FILENAME
from graspformer_jax.training.rundir import RESULT_FILE as RESULT_FILENAME


@dataclass(frozen=True)
class SweepRun:
    """One planned run: its index, its name, the swept ``key=value`` overrides."""

    index: int
    name: str
    assignments: tuple[tuple[str, str], ...]

    def overrides(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.assignments]

    def dirname(self) -> str:
        return f"{self.index:03d}-{self.name}"


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    """``["a.b=1,2", ...]`` -> ``[("a.b", ["1", "2"]), ...]`` (``|`` splits when present)."""
    grid = []
    for item in items:
        if "=" not in item:
            raise config_lib.ConfigError(f"--grid {item!r} must look like key=v1,v2,...")
        key, text = item.split("=", 1)
        values = [v.strip() for v in text.split("|" if "|" in text else ",")]
        if not key.strip() or not all(values):
            raise config_lib.ConfigError(f"--grid {item!r}: empty key or value")
        if key in dict(grid):
            raise config_lib.ConfigError(f"--grid key {key!r} given twice")
        grid.append((key.strip(), values))
    return grid


def parse_point(text: str) -> tuple[tuple[str, str], ...]:
    parts = [p.strip() for p in text.split(";") if p.strip()]
    out = []
    for part in parts:
        if "=" not in part:
            raise config_lib.ConfigError(f"--point {text!r}: {part!r} must look like key=value")
        key, value = part.split("=", 1)
        out.append((key.strip(), value.strip()))
    if not out:
        raise config_lib.ConfigError(f"--point {text!r} is empty")
    return tuple(out)


def _short(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def run_name(assignments) -> str:
    text = "-".join(f"{_short(k)}={v}" for k, v in assignments)
    return re.sub(r"[^A-Za-z0-9=._-]+", "_", text)[:80] or "run"


def plan_runs(grid: list[tuple[str, list[str]]], points: list[tuple]) -> list[SweepRun]:
    """The ordered list of runs of a grid (cartesian product) or of explicit points."""
    if grid and points:
        raise config_lib.ConfigError("use either --grid or --point, not both")
    if grid:
        keys = [k for k, _ in grid]
        combos = [tuple(zip(keys, values, strict=True))
                  for values in itertools.product(*(v for _, v in grid))]
    elif points:
        combos = list(points)
    else:
        raise config_lib.ConfigError("nothing to sweep: give --grid KEY=V1,V2 or --point")
    return [SweepRun(i, run_name(c), c) for i, c in enumerate(combos)]


def run_config(base_recipe: str, base_overrides: list[str], run: SweepRun,
               seed: int) -> config_lib.TrainConfig:
    """The run's config: recipe, the common --set values, its own seed, the swept values."""
    swept = {k for k, _ in run.assignments}
    seed_override = [] if "loop.seed" in swept else [f"loop.seed={seed + run.index}"]
    return config_lib.build_config(base_recipe,
                                   list(base_overrides) + seed_override + run.overrides())


def run_status(workdir: Path, cfg: config_lib.TrainConfig) -> str:
    """``new``, ``finished``, ``diverged``, ``interrupted`` (raises on a config mismatch)."""
    config_path = workdir / CONFIG_FILE
    if not config_path.exists():
        return "new"
    saved = config_lib.load_config(config_path)
    diff = config_lib.config_diff(saved, cfg)
    if diff:
        raise config_lib.ConfigError(
            f"{workdir}: an earlier sweep ran this run with other values at {', '.join(diff)}; "
            "use another --out for a different sweep")
    if (workdir / RESULT_FILENAME).exists():
        return "finished"
    if (workdir / DIVERGED_FILENAME).exists():
        return "diverged"
    return "interrupted"


def collect_row(run: SweepRun, workdir: Path, status: str) -> dict:
    """One results-table row from a run's result.json (or its divergence record)."""
    row = {"run": run.dirname(), "status": status}
    row.update({k: v for k, v in run.assignments})
    cfg = config_lib.load_config(workdir / CONFIG_FILE) if (workdir / CONFIG_FILE).exists() \
        else None
    row["seed"] = None if cfg is None else cfg.loop.seed
    result_path = workdir / RESULT_FILENAME
    if status == "finished" and result_path.exists():
        result = json.loads(result_path.read_text())
        row.update({"final_val_accuracy": result["val_accuracy"],
                    "best_val_accuracy": result["best_val_accuracy"],
                    "best_step": result["best_step"], "steps": result["steps"],
                    "seconds": result["seconds"]})
        row.update({k: result["final_losses"].get(k) for k in LOSS_TERMS})
    elif status == "diverged":
        info = json.loads((workdir / DIVERGED_FILENAME).read_text())
        row.update({"message": info["message"], "seconds": info.get("seconds")})
    return row


def _columns(rows: list[dict], swept_keys: list[str]) -> list[str]:
    cols = ["run", "status", *swept_keys, "seed", "final_val_accuracy", "best_val_accuracy",
            "best_step", *LOSS_TERMS, "steps", "seconds"]
    if any("message" in r for r in rows):
        cols.append("message")
    return cols


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_tables(out: Path, rows: list[dict], swept_keys: list[str], title: str) -> None:
    """results.csv, results.md and results.png in ``out`` (atomic writes)."""
    cols = _columns(rows, swept_keys)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: r.get(c) for c in cols})
    atomic_write_text(out / "results.csv", buf.getvalue())

    lines = [f"# {title}", "",
             "Top-1 rectangle accuracy (angle < 30 deg, Jaccard > 0.25) on the validation split. "
             "The final value is the one to compare; 'best' was picked on the same split, so it "
             "is optimistic.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c)).replace("|", "/") for c in cols) + " |")
    atomic_write_text(out / "results.md", "\n".join(lines) + "\n")

    from graspformer_jax.training.curves import plot_sweep

    labels = [r["run"] for r in rows]
    plot_sweep(labels, [r.get("final_val_accuracy") for r in rows],
               [r.get("best_val_accuracy") for r in rows], out / "results.png", title=title)


def sweep(recipe: str, base_overrides: list[str], runs: list[SweepRun], out: Path, *,
          seed: int = 0, log=print) -> list[dict]:
    """Run (or skip / resume) every planned run in order; returns the table rows."""
    from graspformer_jax.training import loop

    out.mkdir(parents=True, exist_ok=True)
    configs = [run_config(recipe, base_overrides, r, seed) for r in runs]  # validates all first
    swept_keys = list(dict.fromkeys(k for r in runs for k, _ in r.assignments))
    plan = {"recipe": recipe, "set": base_overrides, "seed": seed,
            "runs": [{"dir": r.dirname(), "set": r.overrides()} for r in runs]}
    atomic_write_text(out / "sweep.json", json.dumps(plan, indent=2) + "\n")
    title = f"sweep of {recipe} over {', '.join(swept_keys)}"
    rows = []
    for run, cfg in zip(runs, configs, strict=True):
        workdir = out / "runs" / run.dirname()
        status = run_status(workdir, cfg)
        head = f"[{run.index + 1}/{len(runs)}] {run.dirname()}"
        if status in ("finished", "diverged"):
            log(f"{head}: {status} earlier, skipped")
        else:
            log(f"{head}: {'resuming' if status == 'interrupted' else 'starting'} "
                f"({' '.join(run.overrides())}, seed {cfg.loop.seed})")
            t0 = time.perf_counter()
            try:
                loop.train(cfg, workdir, resume=status == "interrupted",
                           log=lambda text, h=head: log(f"{h} {text}"))
                status = "finished"
            except loop.TrainingDiverged as err:
                status = "diverged"
                atomic_write_text(workdir / DIVERGED_FILENAME, json.dumps(
                    {"message": str(err), "seconds": round(time.perf_counter() - t0, 2)}))
                log(f"{head}: diverged: {err}")
        rows.append(collect_row(run, workdir, status))
        write_tables(out, rows, swept_keys, title)
    log(f"sweep: {len(rows)} runs; results in {out / 'results.md'} (also .csv, .png)")
    return rows


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="default", help="base recipe (default: default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="common override for every run (repeatable)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                        help="values of one key; the grids' cartesian product is run")
    parser.add_argument("--point", action="append", default=[], metavar="'K=V;K=V'",
                        help="one explicit run (repeatable)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="shards for every run (sets data.shards)")
    parser.add_argument("--out", default=None, help="sweep directory (default: runs/sweep)")
    parser.add_argument("--seed", type=int, default=0, help="run i gets loop.seed = SEED + i")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    return parser


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides = list(args.overrides)
    if args.data is not None:
        overrides.append(f"data.shards={args.data}")
    out = Path(args.out or "runs/sweep")
    try:
        runs = plan_runs(parse_grid(args.grid), [parse_point(p) for p in args.point])
        for run in runs:
            run_config(args.recipe, overrides, run, args.seed)
    except (config_lib.ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"sweep: {len(runs)} runs of recipe {args.recipe} in {out}")
    for run in runs:
        print(f"  {run.dirname()}: {' '.join(run.overrides())}")
    if args.dry_run:
        return 0

    from graspformer_jax.training import loop

    logging.getLogger("absl").setLevel(logging.ERROR)
    print(f"compilation cache: {loop.enable_compilation_cache()}", flush=True)
    try:
        sweep(args.recipe, overrides, runs, out, seed=args.seed,
              log=lambda text: print(text, flush=True))
    except (config_lib.ConfigError, FileExistsError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
