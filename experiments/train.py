"""Train the grasp detector.

    python -m experiments.train                       # the embedded default, a few CPU minutes
    python -m experiments.train --recipe cornell_sample_cpu --workdir runs/cornell
    python -m experiments.train --recipe paper --data shards/cornell --init-from weights/swin_t
    python -m experiments.train --recipe cornell_sample_cpu --init-from runs/pretrain  # its encoder
    python -m experiments.train --set optim.lr=3e-4 --set loop.epochs=20 --workdir runs/x
    python -m experiments.train --workdir runs/x --resume   # continue an interrupted run
    python -m experiments.train --workdir runs/x --resume --extend --set loop.steps=600
    python -m experiments.train --set loop.steps=24 --workdir runs/try   # a short try
    python -m experiments.train --data path/to/cornell   # a raw folder: prepared on first use

``--data DIR`` takes shards from ``data_prep`` (``DIR/train``, ``DIR/val``) or a raw Cornell,
VMRD, Jacquard or crop folder (``Images/``, ``Annotations/*.txt``), which is prepared into
``<workdir>/data`` on first use (VMRD: its official trainval / test split, unless ``--set
data.split=...``); it replaces the recipe's data, further sources included. Anything else
stops with one ``error:`` line saying how to run ``data_prep``.

Prints the resolved config, writes it to ``<workdir>/config.json``, then trains with periodic
progress lines, validation, checkpoints (``<workdir>/checkpoints``), ``metrics.jsonl``,
TensorBoard events and ``curves.png``. This entry point also starts JAX's distributed runtime
when it is one of several processes (``GRASPFORMER_*`` variables; docs/scaling.md). Exit status:
0 done, 2 bad arguments, config, data, shards, checkpoint or workdir (one ``error:`` line),
3 non-finite loss (the last good checkpoint is kept).

``--resume`` takes the saved config, with any ``--set`` values applied on top of it; they must
leave it unchanged, except that ``--extend`` lets ``loop.steps`` / ``loop.epochs`` grow (a
cosine schedule is then re-planned over the new length; step and constant schedules go on).
A warm-up longer than the run (a short try of a recipe) is cut to a quarter of the run, and
the run says so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

from graspformer_jax import configs as config_lib
from graspformer_jax.cli import HelpFormatter, command, quiet_libraries
from graspformer_jax.data.prepare import LAYOUT_SPLITS, folder_layout
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.host_memory import retain_freed_memory
from graspformer_jax.studies import pretrain
from graspformer_jax.training import loop, sharding
from graspformer_jax.training.rundir import RunDir

DEFAULT_WORKDIR = "runs/default"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.train", description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
        epilog="recipes: " + ", ".join(config_lib.RECIPES)
        + ". Keys for --set: python -m experiments.train --list-keys")
    parser.add_argument("--recipe", default=None,
                        help="named recipe (default: 'default', or the saved config on --resume)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a config field (dotted path); "
                        "repeatable, applied in order (default: none)")
    parser.add_argument("--workdir", default=None, metavar="DIR",
                        help=f"run directory (default: {DEFAULT_WORKDIR} for the default "
                             "recipe, else runs/<recipe>)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="shards from data_prep (DIR/train, DIR/val: sets data.shards) or "
                             "a raw Cornell / VMRD / Jacquard / crop folder (sets data.source, "
                             "prepared into <workdir>/data) (default: the recipe's own data)")
    parser.add_argument("--init-from", default=None, metavar="DIR",
                        help="start the encoder from imported Swin weights (experiments."
                             "import_swin output) or from another training run's final "
                             "parameters (a workdir: pretraining) (default: from scratch, "
                             "or the recipe's init_from)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the workdir's latest checkpoint (default: a new "
                             "run; an existing finished run is refused)")
    parser.add_argument("--extend", action="store_true",
                        help="with --resume: train a (finished) run for longer, e.g. --set "
                        "loop.steps=N; a cosine schedule is re-planned over the new length")
    parser.add_argument("--list-keys", action="store_true", help="print the --set keys and exit")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config and exit")
    return parser


#: What ``--data`` resets of a recipe's data settings (unless ``--set`` gives them): a recipe's
#: further sources, their sampling weights and its crop belong to its own data.
DATA_RESETS = ("data.repeats=()", "data.more_sources=()", "data.crop=None")


def data_overrides(data: str, overrides: list[str], recipe_split: str = "image") -> list[str]:
    """The ``--set`` values that ``--data DATA`` stands for: ``data.shards`` for shards from
    data_prep (a folder with ``train/``), ``data.source`` for a raw dataset folder (and, for
    a VMRD folder without a ``data.split`` override, its official split; for a folder whose
    layout does not take the recipe's ``recipe_split``, the layout's own default), with
    :data:`DATA_RESETS`. DataError naming the folder: one that does not exist, or anything
    else (with the data_prep command)."""
    given = {o.split("=", 1)[0] for o in overrides}
    resets = [r for r in DATA_RESETS if r.split("=", 1)[0] not in given]
    root = Path(data).expanduser()
    if not root.exists():
        raise DataError(f"{root}: no such folder (--data takes shards from data_prep or a raw "
                        "Cornell, VMRD or Jacquard folder)", "missing_source")
    if (root / "train").is_dir() or (root / "manifest.json").is_file():
        return [f"data.shards={data}", *resets]  # shards: the loop checks train/ and val/
    try:
        layout = folder_layout(root)
    except DataError:
        raise DataError(
            f"{root}: --data takes shards from data_prep ({root / 'train'}, {root / 'val'}) "
            "or a raw Cornell, VMRD, Jacquard or crop folder, and this is neither; prepare it "
            f"with python -m data_prep.cornell --data RAW_FOLDER --out {root} (or "
            "data_prep.vmrd, data_prep.jacquard, data_prep.multigrasp)", "missing_source") from None
    found = [f"data.source={data}", *resets]
    split = ("official" if layout == "vmrd" else None if recipe_split in LAYOUT_SPLITS[layout]
             else "image")
    if "data.split" not in given and split is not None:
        if "data.test_fraction" not in given:
            found.append("data.test_fraction=0")  # first: a test set needs a block split
        found.append(f"data.split={split}")
    return found


def resolve_config(args) -> tuple[config_lib.TrainConfig, Path]:
    """The run's config and workdir from the CLI arguments (on ``--resume`` without a
    recipe: the saved config with the ``--set`` values on top)."""
    recipe = args.recipe or "default"
    workdir = Path(args.workdir or (DEFAULT_WORKDIR if recipe == "default" else f"runs/{recipe}"))
    overrides = list(args.overrides)
    if args.data is not None:
        recipe_split = config_lib.get_recipe(recipe).data.split
        overrides += data_overrides(args.data, overrides, recipe_split)
    if args.init_from is not None:
        overrides.append(f"init_from={args.init_from}")
    saved = RunDir(workdir).config
    if args.resume and args.recipe is None and saved.exists():
        return config_lib.apply_overrides(config_lib.load_config(saved), overrides), workdir
    return config_lib.build_config(recipe, overrides), workdir


@command
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.extend and not args.resume:
        parser.error("--extend continues a run: pass it with --resume")
    if args.list_keys:
        print("\n".join(config_lib.valid_keys(config_lib.TrainConfig)))
        return 0
    cfg, workdir = resolve_config(args)
    if args.print_config:
        print(config_lib.config_to_json(cfg))
        return 0
    retain_freed_memory()  # before JAX's first computation: steps reuse freed memory
    quiet_libraries()  # orbax's info/warning chatter
    sharding.initialize_distributed()  # no-op for one process; must precede any computation
    cache = loop.enable_compilation_cache()
    if jax.process_index() == 0:  # in a multi-process launch only the first process reports
        print(f"config (recipe {cfg.recipe}, workdir {workdir}; "
              f"saved as {RunDir(workdir).config}):")
        print(config_lib.format_config(cfg), flush=True)
        print(f"compilation cache: {cache}", flush=True)
    pretrain.train(cfg, workdir, resume=args.resume, extend=args.extend)  # pretraining first
    return 0


if __name__ == "__main__":
    sys.exit(main())
