"""Diagnostics of Tactile-Patch Encoder pretraining [SPEC 2; paper App. C.2].

All inputs are per patch, with any leading dims ``(..., P)`` or ``(..., P, 3)``: ``active`` is the
contact target ``y_p = 1(q_p > theta_c)``, forces are contact-gated mean forces in normalized units,
distributions sum to one over the patch dim. Metrics over an empty set (e.g. no active patch) are NaN.
"""
from __future__ import annotations

import torch

DIAGNOSTICS = (
    "contact_f1",
    "patch_distribution_kl",
    "active_force_l2",
    "active_force_cosine",
    "inactive_force_magnitude",
    "force_strength_pearson",
)


def contact_f1(pred: torch.Tensor, target: torch.Tensor) -> float:
    """F1 of the predicted contact states (bool, same shape); 1.0 when neither has a contact."""
    pred, target = pred.bool(), target.bool()
    tp = (pred & target).sum().item()
    wrong = (pred ^ target).sum().item()  # false positives + false negatives
    return 1.0 if tp + wrong == 0 else 2 * tp / (2 * tp + wrong)


def patch_distribution_kl(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-8) -> float:
    """Mean ``KL(target || pred)`` over fingers of the canonical patch distributions ``(..., P)``."""
    t = target.double()
    terms = torch.where(t > 0, t * (torch.log(t.clamp_min(eps)) - torch.log(pred.double().clamp_min(eps))), 0.0)
    return terms.sum(-1).mean().item()


def _masked(values: torch.Tensor, mask: torch.Tensor) -> float:
    return values[mask].double().mean().item() if mask.any() else float("nan")


def active_force_l2(pred: torch.Tensor, target: torch.Tensor, active: torch.Tensor) -> float:
    """Mean ``||f_hat - f||`` over active patches; forces ``(..., P, 3)``, ``active`` ``(..., P)``."""
    return _masked(torch.linalg.vector_norm(pred - target, dim=-1), active.bool())


def active_force_cosine(pred: torch.Tensor, target: torch.Tensor, active: torch.Tensor, eps: float = 1e-8) -> float:
    """Mean cosine between predicted and true force directions over active patches."""
    return _masked(torch.nn.functional.cosine_similarity(pred, target, dim=-1, eps=eps), active.bool())


def inactive_force_magnitude(pred: torch.Tensor, active: torch.Tensor) -> float:
    """Mean ``||f_hat||`` over inactive patches (should be ~0)."""
    return _masked(torch.linalg.vector_norm(pred, dim=-1), ~active.bool())


def force_strength_pearson(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Pearson correlation of predicted and true patch force magnitudes over all patches."""
    a = torch.linalg.vector_norm(pred, dim=-1).flatten().double()
    b = torch.linalg.vector_norm(target, dim=-1).flatten().double()
    a, b = a - a.mean(), b - b.mean()
    denom = (a.norm() * b.norm()).item()
    return float("nan") if denom == 0 else (a @ b).item() / denom


def tactile_diagnostics(
    pred_active: torch.Tensor,
    pred_distribution: torch.Tensor,
    pred_force: torch.Tensor,
    active: torch.Tensor,
    distribution: torch.Tensor,
    force: torch.Tensor,
) -> dict[str, float]:
    """The six diagnostics, keyed by the names in ``DIAGNOSTICS``."""
    return {
        "contact_f1": contact_f1(pred_active, active),
        "patch_distribution_kl": patch_distribution_kl(pred_distribution, distribution),
        "active_force_l2": active_force_l2(pred_force, force, active),
        "active_force_cosine": active_force_cosine(pred_force, force, active),
        "inactive_force_magnitude": inactive_force_magnitude(pred_force, active),
        "force_strength_pearson": force_strength_pearson(pred_force, force),
    }
