"""Data sources for LLGD. Every source yields ``Sample``s with the image as stored and the
target's grasps in its pixels; resizing belongs to the model's input pipeline."""

from .common import DEFAULT_PROMPT
from .cornell import CornellDataset
from .folder import FolderDataset, write_folder
from .grasp_anything import GraspAnythingDataset
from .jacquard import JacquardDataset
from .sample import DatasetLayoutError, Sample
from .synthetic import SyntheticDataset

__all__ = [
    "CornellDataset",
    "DEFAULT_PROMPT",
    "DatasetLayoutError",
    "FolderDataset",
    "GraspAnythingDataset",
    "JacquardDataset",
    "Sample",
    "SyntheticDataset",
    "write_folder",
]
