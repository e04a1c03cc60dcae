"""Dataset readers (Cornell, VMRD, Jacquard) yielding ``Sample`` records, and splits."""

from .sample import DataError, ReadReport, Sample

__all__ = ["DataError", "ReadReport", "Sample"]
