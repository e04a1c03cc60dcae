"""The project's expected errors: one base class, and the exit codes the CLIs turn them into.

Every error a user can cause with bad input (a config, a data folder, a shard set, a checkpoint,
an inference bundle) is a :class:`GraspformerError`; its message names the file or key and the
problem. The CLIs (``graspformer_jax.cli.main``) print it as one ``error: ...`` line and exit
with its ``exit_code``; anything else is a bug and keeps its traceback. The subclasses live
beside the code that raises them (``DataError`` in ``data/readers/sample.py``, ``ShardError``
in ``data/shards.py``, ``CheckpointError`` in ``training/checkpoints.py``, ...); only
``ConfigError`` is defined here because every room raises it.
"""

from __future__ import annotations

#: Exit codes of every CLI (``experiments.*``, ``data_prep.*``) besides 0 (done).
EXIT_BAD_INPUT = 2  # bad arguments (argparse), config, data, shards, checkpoint or bundle
EXIT_DIVERGED = 3  # training stopped on a non-finite loss (the last good checkpoint is kept)
EXIT_NOT_REPRODUCED = 3  # experiments.export: the exported function differs from the model


class GraspformerError(Exception):
    """Base of the expected errors; ``exit_code`` is what a CLI exits with."""

    exit_code = EXIT_BAD_INPUT


class ConfigError(GraspformerError, ValueError):
    """A bad override, an unknown key, a value outside its range or a config that does not fit
    the code or the data."""
