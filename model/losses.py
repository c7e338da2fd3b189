"""The training objective: the paper's L_score, L_consistency and L_detection, plus the two
auxiliary heads' losses (grounding, presence), on one batch.

λ(t) choices (the paper leaves them open): L_score uses λ(t) = 1 - α_t, which turns it into
the usual noise-prediction loss ‖ε̂ - z‖²; L_consistency uses λ = 1; L_detection uses
λ(t) = min(σ_data² / c_out(t)², λ_max) (Karras et al.'s weighting, under which F_θ's
error counts the same at every t, capped: see ``objective_losses``), or 1 with
``detection_weighting=False``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F

from core.grasp import success_pairs
from core.schedule import NoiseSchedule

from .networks import LLGD
from .pipeline import ENCODING


@dataclass
class Batch:
    image: torch.Tensor  # (B, 3, S, S) normalised
    text: torch.Tensor  # (B, L, 384) MiniLM token features
    text_mask: torch.Tensor  # (B, L) 0/1
    present: torch.Tensor  # (B,) bool: the prompt's target is in the image
    grasps: torch.Tensor  # (B, M, G) all of the target's grasp vectors, zero-padded
    grasp_mask: torch.Tensor  # (B, M) bool: which rows of ``grasps`` are real
    anchor: torch.Tensor  # (B, 2) the target's grasp centres' mean, in [-1, 1]

    def to(self, device: torch.device) -> "Batch":
        return Batch(**{f.name: getattr(self, f.name).to(device, non_blocking=True) for f in fields(self)})


def grounding_target(anchor: torch.Tensor, centres: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, N) distribution over image tokens: a Gaussian of ``sigma`` ([-1, 1] units) on the
    target's anchor, normalised over the token grid."""
    d2 = ((centres.unsqueeze(0) - anchor.unsqueeze(1)) ** 2).sum(-1)  # (B, N)
    return (-d2 / (2 * sigma**2)).softmax(-1)


def detection_weight(schedule: NoiseSchedule, t: torch.Tensor, cap: float) -> torch.Tensor:
    """λ(t) of L_detection: min(σ_data² / c_out(t)², cap) (see ``objective_losses``)."""
    return (schedule.sigma_data / schedule.c_out(t)).pow(2).clamp(max=cap)


def uniform_grasp(grasps: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, G): one of each row's real grasps, drawn uniformly."""
    pick = (torch.rand(len(grasps), device=grasps.device) * mask.sum(1)).long()
    return grasps[torch.arange(len(grasps), device=grasps.device), pick]


def coupled_grasp(z: torch.Tensor, grasps: torch.Tensor, mask: torch.Tensor, scale: float = 0.5) -> torch.Tensor:
    """(B, G): for each row of noise ``z``, the target's grasp it points to: the grasp whose
    centre is nearest to m + scale·r·z_xy, with m the centres' mean, r their RMS distance
    from it and z_xy the noise of the centre's two entries.

    Why: with x_0 drawn independently of z, the minimiser of L_detection where x_t is mostly
    noise is the mean of the target's grasps, which for a pen's barrel, a hammer's head or a
    whole bottle lies between two grasps, on none: f_θ(x_T) learns to ignore x_T and the
    model is a regression. Coupled, E[x_0 | x_T] is the grasp of x_T's cell: each x_T maps
    to one real grasp, and the M grasps share the noise (docs/model.md). Only the centre's
    noise chooses, so that the cells are regions along the object, a map the network can
    learn; chosen in all six entries (an earlier version), they never were.
    """
    m = mask.unsqueeze(-1).float()
    count = m.sum(1).clamp(min=1.0)
    centres = grasps[..., :2]
    mean = (centres * m).sum(1) / count  # (B, 2)
    rms = (((centres - mean.unsqueeze(1)) ** 2).sum(-1, keepdim=True) * m).sum(1) / count  # (B, 1)
    point = mean + scale * rms.sqrt().clamp(min=1e-3) * z[..., :2]
    d = (point.unsqueeze(1) - centres).pow(2).sum(-1).masked_fill(~mask, float("inf"))
    return grasps[torch.arange(len(grasps), device=grasps.device), d.argmin(1)]


def mean_is_grasp(grasps: torch.Tensor, mask: torch.Tensor, input_size: int) -> torch.Tensor:
    """(B,) bool: whether the mean of each row's real grasp vectors passes the success test
    (``core.grasp``) against one of them. Where it does not (a whole bottle, a pen's barrel,
    a hammer's head: grasps in a row too far apart), the uniform draw's minimiser, that
    mean, is a miss; where it does, the mean overlaps several grasps and is the safest
    answer (docs/model.md, "Why it is no better than a regression")."""
    m = mask.unsqueeze(-1).float()
    mean = (grasps * m).sum(1) / m.sum(1).clamp(min=1.0)
    rows, cols = mask.nonzero(as_tuple=True)

    def rects(vectors: torch.Tensor) -> np.ndarray:
        return ENCODING.decode_rects(vectors.detach().float().cpu().numpy(), (input_size, input_size))

    hit = success_pairs(rects(mean[rows]), rects(grasps[rows, cols]))
    out = np.zeros(len(grasps), dtype=bool)
    np.logical_or.at(out, rows.cpu().numpy(), hit)
    return torch.from_numpy(out).to(grasps.device)


def interval_draw(boundaries: torch.Tensor, b: int, small_fraction: float = 0.0, small_max: float = 0.0) -> torch.Tensor:
    """(b,) indices i of [t_i, t_{i+1}]: uniform (the paper's), except that a share
    ``small_fraction`` is uniform over the intervals with t_{i+1} <= ``small_max``."""
    i = torch.randint(0, len(boundaries) - 1, (b,), device=boundaries.device)
    if small_fraction > 0:
        below = max(1, int((boundaries[1:] <= small_max).sum()))
        pick = torch.rand(b, device=boundaries.device) < small_fraction
        i = torch.where(pick, torch.randint(0, below, (b,), device=boundaries.device), i)
    return i


def objective_losses(
    model: LLGD,
    target_model: LLGD | None,
    batch: Batch,
    boundaries: torch.Tensor,
    grounding_sigma: float,
    **head_options,
) -> dict[str, torch.Tensor]:
    """All losses of one batch, unweighted; targets of absent prompts only train presence.
    ``head_options`` are ``head_losses``' keyword arguments (the draw, λ(t), draws, small t)."""
    y, presence_logit, ground_logits = model.encoder(batch.image, batch.text, batch.text_mask)
    y, presence_logit, ground_logits = y.float(), presence_logit.float(), ground_logits.float()
    losses = {"presence": F.binary_cross_entropy_with_logits(presence_logit, batch.present.float())}

    keep = batch.present
    if not keep.any():
        zero = y.sum() * 0.0
        return losses | {"grounding": zero, "score": zero, "consistency": zero, "detection": zero}
    y, grasps, grasp_mask = y[keep], batch.grasps[keep], batch.grasp_mask[keep]
    if model.cfg.grounding:
        target = grounding_target(batch.anchor[keep], model.encoder.centres, grounding_sigma)
        losses["grounding"] = -(target * ground_logits[keep].log_softmax(-1)).sum(-1).mean()
    else:  # the ablation: the attention readout stays, unsupervised
        losses["grounding"] = ground_logits.sum() * 0.0

    return losses | head_losses(model, target_model, y, grasps, grasp_mask, boundaries, **head_options)


def head_losses(
    model: LLGD,
    target_model: LLGD | None,
    y: torch.Tensor,
    grasps: torch.Tensor,
    grasp_mask: torch.Tensor,
    boundaries: torch.Tensor,
    detection_weighting: bool = True,
    detection_weight_cap: float = 4.0,
    grasp_draw: str = "uniform",
    coupling_scale: float = 0.5,
    draws: int = 1,
    small_t: tuple[float, float] = (0.0, 0.0),
    uniform_rows: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The losses of the heads on conditions ``y`` (B, D) of present targets: L_score,
    L_consistency and L_detection (or the regression's L2). ``uniform_rows`` (B,) is
    ``mean_is_grasp`` of the rows where the caller has it already (model.refit)."""
    schedule: NoiseSchedule = model.schedule
    losses: dict[str, torch.Tensor] = {}
    if model.objective == "regression":
        losses["detection"] = (model.regression(y) - uniform_grasp(grasps, grasp_mask)).pow(2).sum(-1).mean()
        return losses

    # the selective draw keeps the uniform one where the mean of the target's grasps is one of them
    if grasp_draw == "selective" and uniform_rows is None:
        uniform_rows = mean_is_grasp(grasps, grasp_mask, model.cfg.input_size)
    if draws > 1:
        # K noise draws per condition: the encoder's pass (most of a step's cost) serves
        # K (x_t, x_0) pairs, each with its own grasp, so that the MLPs see how x_T matters.
        y, grasps, grasp_mask = (v.repeat_interleave(draws, 0) for v in (y, grasps, grasp_mask))
        if uniform_rows is not None:
            uniform_rows = uniform_rows.repeat_interleave(draws, 0)
    x0 = uniform_grasp(grasps, grasp_mask)  # one ground-truth grasp per draw, where a target has several
    b = x0.shape[0]
    # L_score: t ~ U[eps, T], x_t ~ p(x_t | x_0); with λ = 1 - α_t it is ‖ε̂ - z‖².
    t = schedule.eps + torch.rand(b, device=x0.device) * (schedule.T - schedule.eps)
    z = torch.randn_like(x0)
    eps_hat = model.score.net(schedule.add_noise(x0, z, t[:, None]), t, y)
    losses["score"] = (eps_hat - z).pow(2).sum(-1).mean()

    # L_consistency: i ~ U{1..N-1}; x̂_{t_i} is one Euler step of the PF-ODE with the
    # teacher s_φ from x_{t_{i+1}}; the target f_θ⁻ is an EMA of θ, without gradient.
    i = interval_draw(boundaries, b, *small_t)
    t_lo, t_hi = boundaries[i], boundaries[i + 1]
    z = torch.randn_like(x0)
    if grasp_draw == "coupled":  # x_0 follows z (see coupled_grasp); the score network keeps the uniform draw
        x0 = coupled_grasp(z, grasps, grasp_mask, coupling_scale)
    elif grasp_draw == "selective":  # coupled only where the mean of the grasps is none of them
        x0 = torch.where(uniform_rows[:, None], x0, coupled_grasp(z, grasps, grasp_mask, coupling_scale))
    x_hi = schedule.add_noise(x0, z, t_hi[:, None])
    f_hi = model.consistency(x_hi, t_hi, y)
    with torch.no_grad():
        s = model.score(x_hi, t_hi, y.detach())
        x_lo = schedule.euler_step(x_hi, s, t_hi[:, None], t_lo[:, None])
        f_lo = (target_model or model).consistency(x_lo, t_lo, y.detach())
    losses["consistency"] = (f_hi - f_lo).pow(2).sum(-1).mean()

    # L_detection: λ(t_i)‖f_θ(x_{t_i}, t_i, y) - x_0‖², on the same noisy sample (i + 1 ~ U{2..N}),
    # with λ(t) = min(σ_data² / c_out(t)², λ_max): 1 where x_t is mostly noise, larger
    # towards ε. With λ = 1 the error at small and middle t is scaled by c_out² ≪ 1 and F_θ
    # barely learns to denoise there, so that a re-noising step of Algorithm 1 does not
    # refine. Uncapped, λ reaches ~10⁴ next to ε (t < 2), where sampling never calls the
    # network, and those few terms take the gradient clip's whole budget; λ_max = 4 (reached
    # at t ≈ 85) keeps the weighting where the sampler works.
    weight = detection_weight(schedule, t_hi, detection_weight_cap) if detection_weighting else torch.ones_like(t_hi)
    losses["detection"] = (weight * (f_hi - x0).pow(2).sum(-1)).mean()
    return losses
