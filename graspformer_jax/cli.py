"""What every command-line tool (``experiments.*``, ``data_prep.*``) shares.

``@command`` turns the project's expected errors (:class:`~graspformer_jax.errors.GraspformerError`:
a bad config, data folder, shard set, checkpoint or bundle; and ``OSError``: a file that cannot
be read or written) into one ``error: ...`` line on stderr and the error's exit code (2, or 3
for a diverged training run); anything else is a bug and keeps its traceback. ``crop_arg`` is
the argparse type of every ``--crop`` option. The decoding flags several CLIs share
(``--max-grasps``, ``--max-per-class``, ``--rank-decay``, ``--score-threshold``,
``--nms-iou``, ``--candidates``) have one reading each here (``count_or_all`` and its kin;
their ``*_arg`` argparse types), which the service's query parameters use too;
``add_vote_iou_argument`` adds ``--vote-iou``. ``HelpFormatter`` is every parser's
``formatter_class``: the description as written, and each option's default in its help.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
from collections.abc import Callable

from graspformer_jax.data.transforms import parse_crop
from graspformer_jax.errors import EXIT_BAD_INPUT, ConfigError, GraspformerError
from graspformer_jax.evaluation.decode import check_vote_iou
from graspformer_jax.library_logs import drop_library_noise


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description and epilog as written; an option that takes a value and has a default
    gets ``(default: X)`` after its help, unless the help already says what its default is
    (options whose default is None must say it in words: ``(default: runs/<recipe>)``)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        takes_value = action.nargs != 0
        if (takes_value and action.default not in (None, argparse.SUPPRESS)
                and "default" not in text.lower() and not action.required):
            text += " (default: %(default)s)"
        return text


def command(main: Callable[..., int]) -> Callable[..., int]:
    """Wrap a CLI's ``main(argv) -> exit code``: expected errors become one ``error:`` line."""

    @functools.wraps(main)
    def run(*args, **kwargs) -> int:
        try:
            return main(*args, **kwargs)
        except GraspformerError as err:
            print(f"error: {err}", file=sys.stderr)
            return err.exit_code
        except OSError as err:
            print(f"error: {err}", file=sys.stderr)
            return EXIT_BAD_INPUT

    return run


def crop_arg(text: str):
    """``--crop`` values: ``centre``, ``pad``, ``full`` or ``x0,y0,side`` (see
    ``data.transforms.parse_crop``); argparse reports a bad one as a usage error."""
    try:
        return parse_crop(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


# ----------------------------------------------------------------------------- decoding flags
# One reading of each decoding flag the CLIs share (predict, eval, serve, export) and of the
# service's query parameters: a value means the same wherever it is given. A flag left out is
# None (the model's own setting); ALL and OFF are the words that switch a cap or a decay off.

#: ``--max-grasps all`` / ``--max-per-class all``: no cap (``DecodeSettings``: None).
ALL = "all"
#: ``--rank-decay none``: no decay (``DecodeSettings.rank_decay``: None).
OFF = "none"


def _number(text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return float("nan")
    return value


def count_or_all(text: str) -> int | str:
    """A positive whole number, or :data:`ALL`; ValueError otherwise (0, -1, 2.5, words)."""
    word = str(text).strip().lower()
    if word == ALL:
        return ALL
    if not (word.isascii() and word.isdigit()) or int(word) < 1:
        raise ValueError(f"expected a positive integer or 'all', got {text!r}")
    return int(word)


def positive_count(text: str) -> int:
    """A positive whole number; ValueError otherwise."""
    word = str(text).strip()
    if not (word.isascii() and word.isdigit()) or int(word) < 1:
        raise ValueError(f"expected a positive integer, got {text!r}")
    return int(word)


def count(text: str) -> int:
    """A whole number >= 0; ValueError otherwise."""
    word = str(text).strip()
    if not (word.isascii() and word.isdigit()):
        raise ValueError(f"expected a whole number >= 0, got {text!r}")
    return int(word)


def non_negative_number(text: str) -> float:
    """A finite number >= 0 (seconds, sizes); ValueError otherwise."""
    value = _number(text)
    if not 0.0 <= value < float("inf"):
        raise ValueError(f"expected a number >= 0, got {text!r}")
    return value


def positive_number(text: str) -> float:
    """A finite number > 0; ValueError otherwise."""
    value = _number(text)
    if not 0.0 < value < float("inf"):
        raise ValueError(f"expected a number > 0, got {text!r}")
    return value


def unit_interval(text: str) -> float:
    """A number in [0, 1] (a score threshold, an NMS overlap); ValueError otherwise."""
    value = _number(text)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"expected a number in [0, 1], got {text!r}")
    return value


def rank_decay(text: str) -> float | str:
    """A number in (0, 1] (``decode.decay_by_class_rank``), or :data:`OFF`."""
    if str(text).strip().lower() == OFF:
        return OFF
    value = _number(text)
    if not 0.0 < value <= 1.0:
        raise ValueError(f"expected a number in (0, 1] or 'none', got {text!r}")
    return value


def _argparse_type(read: Callable) -> Callable:
    """``read`` as an argparse ``type``: its ValueError becomes the usage error's text."""

    @functools.wraps(read)
    def parse(text: str):
        try:
            return read(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


count_or_all_arg = _argparse_type(count_or_all)    # --max-grasps, --max-per-class
positive_count_arg = _argparse_type(positive_count)  # --candidates, --top-k-accuracy, ...
count_arg = _argparse_type(count)                  # --pictures
unit_interval_arg = _argparse_type(unit_interval)  # --score-threshold, --nms-iou, --min-score
non_negative_number_arg = _argparse_type(non_negative_number)  # --grace-s
positive_number_arg = _argparse_type(positive_number)  # --max-body-mb
rank_decay_arg = _argparse_type(rank_decay)        # --rank-decay


def decode_value(value):
    """A parsed flag's value as ``DecodeSettings`` holds it: ALL and OFF -> None."""
    return None if value in (ALL, OFF) else value


def _vote_iou_arg(text: str) -> float:
    """``--vote-iou`` values: ``decode.check_vote_iou``'s rule, as an argparse error."""
    try:
        return check_vote_iou(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_vote_iou_argument(parser: argparse.ArgumentParser, note: str = "") -> None:
    """``--vote-iou IOU`` (``DecodeSettings.vote_iou``, default None: off); ``note`` ends the
    help text."""
    parser.add_argument("--vote-iou", type=_vote_iou_arg, default=None, metavar="IOU",
                        help="box voting: each kept grasp's box becomes the score-weighted mean "
                             "of the candidates overlapping it by IoU > this, in [0, 1) "
                             f"(default: off){note}")


def quiet_libraries() -> None:
    """Hide orbax/absl's informational warnings in a CLI (library use drops only the known
    noise: ``library_logs.drop_library_noise``)."""
    drop_library_noise()
    logging.getLogger("absl").setLevel(logging.ERROR)
