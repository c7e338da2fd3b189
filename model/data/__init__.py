"""Data sources for LLGD. Every source yields ``Sample``s with the image as stored and the
target's grasps in its pixels; resizing belongs to the model's input pipeline."""

from .grasp_anything import DatasetLayoutError, GraspAnythingDataset
from .sample import Sample
from .synthetic import SyntheticDataset

__all__ = ["DatasetLayoutError", "GraspAnythingDataset", "Sample", "SyntheticDataset"]
