"""Dataset readers: Cornell, VMRD and Jacquard folders -> ``Sample`` records (``sample.py``)."""

from graspformer_jax.data.readers.sample import DataError, ReadReport, Sample

__all__ = ["DataError", "ReadReport", "Sample"]
