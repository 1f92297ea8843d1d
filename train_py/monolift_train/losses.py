"""The MonoLift objective: L = L_actor + λs·L_SD + λt·L_TD + λa·L_AD (paper Eqs. 1–4).

One function per term; :func:`monolift_loss` combines them for a variant and returns
``(loss, parts)`` so every term is logged.

Where gradients stop (``loss.detach_teacher``, default true): in the three distillation
terms the teacher side is a constant target. The teacher learns only from the expert
through its own Eq. 1 term; the distillation terms move only the student path. Because the
encoder, decoder and head are shared, "only the student path" means: gradient reaches the
shared weights through the student's forward pass, never through the teacher's, and the
teacher-only fusion attention receives none from distillation.
"""

from __future__ import annotations

import math

import torch

from .config import SPATIAL_NORMS, LossConfig

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_nll(mean: torch.Tensor, std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 1, L_actor = -E[log π(a* | o, g)] for a diagonal Gaussian policy.

    mean, std, target: [B, A] (normalised action space). Returns a scalar: the negative
    log-density summed over the A dimensions, averaged over the batch.
    """
    z = (target - mean) / std
    nll = 0.5 * z.pow(2) + torch.log(std) + _LOG_SQRT_2PI  # (B, A)
    return nll.sum(-1).mean()


_NORM_EPS = 1e-5


def standardise_over_frames(f: torch.Tensor) -> torch.Tensor:
    """Every (token, channel) to zero mean and unit variance across the F frames of the batch.

    f: [F, N, D]; the statistics are per token position and channel over the F frames
    (biased variance, + 1e-5). What is the same in every frame (a fixed spatial pattern, a
    constant) comes out as ~0, so only what distinguishes one frame from another is compared.
    """
    mu = f.mean(0, keepdim=True)
    var = f.var(0, unbiased=False, keepdim=True)
    return (f - mu) / torch.sqrt(var + _NORM_EPS)


def binned_cross_entropy(logits: torch.Tensor, centres: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The discrete head's actor loss (RT-1): each target dimension's nearest bin is the
    class. logits [B, A, K], centres [A, K], target [B, A]; cross-entropy summed over the A
    dimensions, averaged over the batch."""
    cls = (target.unsqueeze(-1) - centres).abs().argmin(-1)  # (B, A)
    ce = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), cls.reshape(-1), reduction="none")
    return ce.reshape(cls.shape).sum(-1).mean()


def actor_loss(path: dict, target: torch.Tensor) -> torch.Tensor:
    """Eq. 1 for a Gaussian head; the binned cross-entropy for a discrete one (its path
    carries ``logits`` and the bin ``centres``)."""
    if "logits" in path:
        return binned_cross_entropy(path["logits"], path["centres"], target)
    return gaussian_nll(path["mean"], path["std"], target)


def spatial_distillation(
    f_student: torch.Tensor, f_teacher: torch.Tensor, history: int, norm: str = "none"
) -> torch.Tensor:
    """Eq. 2, L_SD = 1/H Σ_t ‖F_spa,t^S − F_spa,t^T‖².

    f_student, f_teacher: [B*H, N, D] frame-major spatial tokens. F_spa,t is a set of N
    tokens here, so ‖·‖² is the squared L2 norm over D of each token, averaged over the N
    tokens (for N = 1 this is Eq. 2 verbatim). Then the mean over the H frames and the batch.

    norm = "none" is Eq. 2 as written. With the one shared encoder on both sides it has a
    trivial minimum, an E whose output does not depend on the image, and our reduced runs
    found it (the student ignored its images, 0% success; README "Reduced protocol").
    norm = "frame" first standardises both sides across the frames of the batch
    (:func:`standardise_over_frames`): the loss becomes 2·Σ_D(1 − corr) per token, the
    correlation taken over frames; it is scale-free, and an image-independent student
    scores the maximum instead of zero. (Standardising over all tokens of the batch is not
    enough: a fixed spatial pattern, the same in every frame, still matches; measured.)
    """
    if norm == "frame":
        f_student, f_teacher = standardise_over_frames(f_student), standardise_over_frames(f_teacher)
    elif norm != "none":
        raise ValueError(f"spatial norm must be one of {SPATIAL_NORMS}, got {norm!r}")
    per_token = (f_student - f_teacher).pow(2).sum(-1)  # (B*H, N)
    per_frame = per_token.mean(-1).reshape(-1, history)  # (B, H)
    return per_frame.mean(-1).mean()


def central_difference(f: torch.Tensor) -> torch.Tensor:
    """G_t = ∇_t F_t ≈ (F_{t+1} − F_{t−1}) / 2 for the central H−2 steps.

    f: [B, H, D] -> [B, H−2, D]. Requires H >= 3.
    """
    if f.shape[1] < 3:
        raise ValueError(f"central differences need H >= 3 frames, got H = {f.shape[1]}")
    return 0.5 * (f[:, 2:] - f[:, :-2])


def temporal_distillation(tem_student: torch.Tensor, tem_teacher: torch.Tensor) -> torch.Tensor:
    """Eq. 3, L_TD = 1/(H−2) Σ_{t central} ‖G_t^S − G_t^T‖².

    tem_student, tem_teacher: [B, H, D] decoder outputs at the spatial-token positions
    (F_tem). ‖·‖² sums over D; the mean runs over the H−2 central steps and the batch.
    """
    g_s, g_t = central_difference(tem_student), central_difference(tem_teacher)
    return (g_s - g_t).pow(2).sum(-1).mean()


def action_distillation(mean_t, std_t, mean_s, std_s) -> torch.Tensor:
    """Eq. 4, L_AD = KL(A^T ‖ A^S) for diagonal Gaussians, closed form:

    KL = Σ_d [ log(σ_S/σ_T) + (σ_T² + (μ_T − μ_S)²) / (2σ_S²) − ½ ].
    All inputs [B, A]; summed over A, averaged over the batch.
    """
    var_s = std_s.pow(2)
    kl = torch.log(std_s / std_t) + (std_t.pow(2) + (mean_t - mean_s).pow(2)) / (2.0 * var_s) - 0.5
    return kl.sum(-1).mean()


def term_weights(lc: LossConfig, k) -> dict:
    """Each loss term's weight in the total at distillation scale ``k`` (the one place the
    total's weighting lives: :func:`monolift_loss` and the gradient-norm log use it)."""
    return {
        "actor_student": 1.0,
        "actor_teacher": 1.0,
        "spatial": k * lc.lambda_spatial,
        "temporal": k * lc.lambda_temporal,
        "action": k * lc.lambda_action,
    }


def monolift_loss(
    out: dict,
    target: torch.Tensor,
    lc: LossConfig,
    history: int,
    step: int | None = None,
    scale: float | torch.Tensor | None = None,
):
    """Total loss for the configured variant at training step ``step``.

    out: MonoLift.forward's dict ({"student": ..., "teacher": ...}); target [B, A].
    The distillation weights are scaled by ``lc.distill_scale(step)`` (the warm-up), or by
    ``scale`` when given (the training step passes it as a tensor).
    Returns (loss, parts) where parts maps each term's name to its (undetached, unweighted)
    value.
    """
    parts: dict[str, torch.Tensor] = {}
    loss = target.new_zeros(())
    s, t = out.get("student"), out.get("teacher")
    if s is not None:
        parts["actor_student"] = actor_loss(s, target)
        loss = loss + parts["actor_student"]
    if t is not None and not lc.frozen_teacher:  # a frozen teacher learns nothing here
        parts["actor_teacher"] = actor_loss(t, target)
        loss = loss + parts["actor_teacher"]
    if s is None or t is None:
        return loss, parts

    k = lc.distill_scale(step) if scale is None else scale
    w = term_weights(lc, k)

    def tgt(x: torch.Tensor) -> torch.Tensor:
        return x.detach() if lc.detach_teacher else x

    if lc.uses_spatial:
        parts["spatial"] = spatial_distillation(s["spa"], tgt(t["spa"]), history, lc.spatial_norm)
        loss = loss + w["spatial"] * parts["spatial"]
    if lc.uses_temporal:
        parts["temporal"] = temporal_distillation(s["tem"], tgt(t["tem"]))
        loss = loss + w["temporal"] * parts["temporal"]
    if lc.uses_action:
        parts["action"] = action_distillation(tgt(t["mean"]), tgt(t["std"]), s["mean"], s["std"])
        loss = loss + w["action"] * parts["action"]
    return loss, parts
