"""Library noise: the absl warnings orbax prints each time a read-only checkpoint manager opens
(``Given directory is read only=...``), dropped by a filter on the ``absl`` logger. Every other
absl message, warnings and errors included, passes; nothing else is reconfigured."""

from __future__ import annotations

import logging

#: How the dropped messages start: what orbax says on opening a checkpoint to read it.
NOISE_PREFIXES = ("Given directory is read only", "CheckpointManagerOptions.read_only=True")


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(NOISE_PREFIXES)


_FILTER = _DropNoise()


def drop_library_noise() -> None:
    """Install the filter on the ``absl`` logger (idempotent)."""
    logger = logging.getLogger("absl")
    if _FILTER not in logger.filters:
        logger.addFilter(_FILTER)
