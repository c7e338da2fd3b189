"""Checkpoint -> model bundle (ONNX graphs + manifest) with parity checks against torch.

Built by the export issue; the bundle's contract is in DESIGN.md."""
