"""A procedural language-grasp dataset: scenes of everyday objects with named parts, prompts
that name exactly one of them, and every valid grasp of it. See docs/data.md."""

from .dataset import DATASET_VERSION, SPLIT_SEEDS, SPLITS, SyntheticDataset

__all__ = ["DATASET_VERSION", "SPLITS", "SPLIT_SEEDS", "SyntheticDataset"]
