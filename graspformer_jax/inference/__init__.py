"""Inference: ``predictor`` (what a robot loads: an exported bundle -> grasps; light),
``live`` (a Predictor over a training checkpoint's model), ``export`` (checkpoint -> bundle).

Importing this package loads only the light part: ``inference.load(bundle_dir)``.
"""

from graspformer_jax.inference.predictor import (
    DecodeSettings,
    InferenceError,
    Prediction,
    Predictor,
    is_bundle,
    load,
)

__all__ = ["DecodeSettings", "InferenceError", "Prediction", "Predictor", "is_bundle", "load"]
