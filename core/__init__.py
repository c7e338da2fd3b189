"""LLGD's torch-free core: grasp geometry and the success metric, the model's grasp vector,
the image <-> model-input map, the noise schedule and samplers, the merge of K hypotheses. Training, export and the service all import it; it needs
numpy only."""

from .encoding import GRASP_VECTOR_SIZE, GraspEncoding, InputTransform
from .grasp import Grasp, angle_difference, iou, is_success
from .metrics import auroc, harmonic_mean, seen_unseen_summary, success_rate

__all__ = [
    "GRASP_VECTOR_SIZE",
    "Grasp",
    "GraspEncoding",
    "InputTransform",
    "angle_difference",
    "auroc",
    "harmonic_mean",
    "iou",
    "is_success",
    "seen_unseen_summary",
    "success_rate",
]
