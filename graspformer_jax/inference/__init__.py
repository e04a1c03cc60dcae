"""Inference: ``predictor`` (what a robot loads: an exported bundle -> grasps; light),
``shipped`` (the trained models inside the package, by name), ``tta`` (test-time
augmentation around a predictor), ``frames`` (image folders and videos), ``live`` (a
Predictor over a training checkpoint's model), ``export`` (checkpoint -> bundle),
``service`` (the HTTP service; needs the optional extra ``serve``), ``options`` (the CLIs'
model and decoding flags).

Importing this package loads only the light part: ``inference.load("cornell")`` or
``inference.load(bundle_dir)``.
"""

from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference.predictor import (
    InferenceError,
    Prediction,
    Predictor,
    is_bundle,
    load,
)

__all__ = ["DecodeSettings", "InferenceError", "Prediction", "Predictor", "is_bundle", "load"]
