"""Every CLI speaks one vocabulary and explains itself: each option and positional has help
text, the help of everything that takes a value states its default (or says it is required),
and the usage line reads ``python -m ...``."""

import argparse
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIS = ["experiments.train", "experiments.cv", "experiments.sweep", "experiments.eval",
        "experiments.predict", "experiments.export", "experiments.import_swin",
        "data_prep.cornell", "data_prep.vmrd", "data_prep.jacquard", "data_prep.multigrasp"]
if (ROOT / "experiments" / "serve.py").exists():
    CLIS.append("experiments.serve")


def parser_of(module_name: str) -> argparse.ArgumentParser:
    module = importlib.import_module(module_name)
    assert hasattr(module, "build_parser"), f"{module_name} has no build_parser()"
    return module.build_parser()


def help_text(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The action's help as ``--help`` prints it (the formatter's additions included)."""
    return parser._get_formatter()._expand_help(action)


@pytest.mark.parametrize("module_name", CLIS)
def test_usage_reads_python_dash_m(module_name):
    parser = parser_of(module_name)
    assert parser.prog == f"python -m {module_name}"
    assert parser.format_usage().startswith(f"usage: python -m {module_name}")


@pytest.mark.parametrize("module_name", CLIS)
def test_every_option_has_help_that_states_its_default(module_name):
    parser = parser_of(module_name)
    missing, no_default = [], []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        if not action.help or action.help == argparse.SUPPRESS:
            missing.append(name)
            continue
        takes_value = action.nargs != 0  # flags (store_true, ...) are off unless given
        if takes_value and not action.required:
            text = help_text(parser, action).lower()
            if "default" not in text:
                no_default.append(f"{name}: {text!r}")
    assert not missing, f"{module_name}: no help for {missing}"
    assert not no_default, f"{module_name}: help without its default: {no_default}"


@pytest.mark.parametrize("module_name", CLIS)
def test_old_spellings_are_aliases_of_the_shared_vocabulary(module_name):
    # an input folder is --data, a run directory --workdir, a run or bundle --checkpoint and
    # outputs --out; where a CLI still accepts --src it is the same option as --data (or, for
    # import_swin's weights file, --checkpoint)
    parser = parser_of(module_name)
    for action in parser._actions:
        if "--src" in action.option_strings:
            assert {"--data", "--checkpoint"} & set(action.option_strings), (
                f"{module_name}: --src is not an alias of --data / --checkpoint")


#: The decoding flags several CLIs share: texts every one of them accepts, texts every one of
#: them refuses (argparse: exit 2 with one error line).
SHARED_DECODE_FLAGS = {
    "--max-grasps": (("all", "1", "20"), ("0", "-1", "2.5", "lots", "nan")),
    "--max-per-class": (("all", "1", "3"), ("0", "-1", "2.5", "x")),
    "--score-threshold": (("0", "0.5", "1"), ("-0.1", "1.5", "nan", "x")),
    "--nms-iou": (("0", "0.3", "1"), ("-1", "1.5", "nan", "x")),
    "--vote-iou": (("0", "0.5"), ("1", "-0.1", "nan", "x")),
    "--rank-decay": (("0.25", "1", "none"), ("0", "-1", "1.5", "nan", "x")),
    "--candidates": (("1", "100"), ("0", "-1", "2.5", "x")),
    "--top-k-accuracy": (("1", "5"), ("0", "-1", "2.5", "x")),
}
#: Counts of one CLI each: refused when they mean nothing (a traceback for --batch-size 0).
COUNTS = {
    ("experiments.eval", "--batch-size"): (("1", "8"), ("0", "-1", "x")),
    ("experiments.eval", "--limit"): (("1",), ("0", "-1", "x")),
    ("experiments.eval", "--pictures"): (("0", "3"), ("-1", "2.5", "x")),
    ("experiments.predict", "--viz-grasps"): (("1", "5"), ("0", "-1", "x")),
    ("experiments.serve", "--max-batch"): (("1", "8"), ("0", "-1", "x")),
    ("experiments.serve", "--max-pixels"): (("1000",), ("0", "-1", "x")),
}


def _option(parser: argparse.ArgumentParser, flag: str):
    return next((a for a in parser._actions if flag in a.option_strings), None)


@pytest.mark.parametrize("flag", sorted(SHARED_DECODE_FLAGS))
def test_shared_decoding_flags_have_one_meaning_in_every_cli(flag):
    """predict, eval, serve and export read each shared decoding flag with one function: the
    same texts accepted (with the same value) and refused everywhere."""
    good, bad = SHARED_DECODE_FLAGS[flag]
    users = {m: a for m in CLIS if (a := _option(parser_of(m), flag)) is not None}
    assert len(users) >= 2, f"{flag}: used by {sorted(users)} only"
    types = {m: a.type for m, a in users.items()}
    assert len(set(types.values())) == 1, f"{flag}: read differently: {types}"
    read = next(iter(types.values()))
    values = [read(text) for text in good]
    assert len({repr(v) for v in values}) == len(good)  # each text its own meaning
    for text in bad:
        with pytest.raises((argparse.ArgumentTypeError, ValueError, TypeError)):
            read(text)


@pytest.mark.parametrize("module_name, flag", sorted(COUNTS))
def test_counts_refuse_what_means_nothing(module_name, flag):
    good, bad = COUNTS[(module_name, flag)]
    read = _option(parser_of(module_name), flag).type
    assert [read(text) for text in good] == [int(text) for text in good]
    for text in bad:
        with pytest.raises((argparse.ArgumentTypeError, ValueError, TypeError)):
            read(text)
