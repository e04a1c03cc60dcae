"""The old home of :mod:`graspformer_jax.inference.tta` (test-time augmentation), kept only
while the callers that still import it from here move; import ``inference.tta`` instead."""

from graspformer_jax.inference.tta import *  # noqa: F403
from graspformer_jax.inference.tta import SPEC_HELP  # noqa: F401 (named for the old callers)
