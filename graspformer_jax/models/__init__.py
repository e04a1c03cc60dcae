"""The network: Swin encoder, fusion decoder, grasp heads (see ``detector.py``)."""
