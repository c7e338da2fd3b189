"""Checkpoint -> model bundle (ONNX graphs + manifest) with parity checks against torch.

The bundle's contract is core/manifest.py (what the service loads)."""
