"""graspformer-jax: a JAX/Flax Swin-Transformer grasp detector (Dong & Yu)."""

__version__ = "0.1.0"
