"""The network: Swin encoder, fusion decoder, grasp heads (see ``detector.py``)."""

from graspformer_jax.models.detector import DetectorConfig, GraspDetector, detector_config
from graspformer_jax.models.head import GraspHeadOutput, decode_box
from graspformer_jax.models.swin import SwinConfig, swin_config

__all__ = ["DetectorConfig", "GraspDetector", "GraspHeadOutput", "SwinConfig", "decode_box",
           "detector_config", "swin_config"]
