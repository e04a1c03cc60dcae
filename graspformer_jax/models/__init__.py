"""The network: Swin encoder (``swin.py``), fusion decoder (``decoder.py``), grasp heads
(``head.py``), assembled in ``detector.py``; level names and strides in ``levels.py``; the
importer of official Swin weights in ``import_weights.py``. Configs: ``graspformer_jax.configs``.
"""
