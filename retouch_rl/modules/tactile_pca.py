"""RDP's tactile encoding: a per-finger PCA of the raw taxel values [paper App. B "Reactive Diffusion Policy"].

App. B: "Each finger's 360-dimensional raw tactile vector is reduced to 20 dimensions using PCA,
yielding a 100-dimensional tactile representation across the five fingers. The PCA basis is fitted
only on the pooled training data from all seven tasks and shared across all task-specific policies."

| step | function | shapes |
|---|---|---|
| moments of the pooled frames | ``PCAMoments.add`` (``fit_tactile_pca`` streams the batches) | ``(n, F, N, 3)`` frame batches |
| basis | ``PCAMoments.finish`` / ``fit_tactile_pca`` | per finger: mean ``(3N,)``, top ``D`` eigenvectors ``(D, 3N)`` |
| projection | ``TactilePCA.transform`` | ``(..., F, N, 3) -> (..., F, D)`` |
| RDP's input scale | ``TactilePCA.embed`` | ``(..., F, N, 3) -> (..., F * D)``, each component / its training std |

The basis is the eigen-decomposition (``torch.linalg.eigh``, float64) of each finger's covariance,
accumulated over the frames in one streaming pass: the pooled training set of seven tasks does not
fit in memory as one matrix for an SVD, and its 360 x 360 moments do. Each component's sign is fixed
(its largest-magnitude entry is positive), so a refit on the same frames gives the same basis.
"""
from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from retouch_rl.schema import FORCE_AXES, STD_FLOOR, check_tensor

PCA_DIM = 20  # components per finger [App. B]


class PCAMoments:
    """Running first and second moments of each finger's flattened taxel vector, in float64."""

    def __init__(self, num_fingers: int, taxels: int) -> None:
        self.num_fingers, self.taxels = num_fingers, taxels
        width = taxels * FORCE_AXES
        self.count = 0
        self.total = torch.zeros(num_fingers, width, dtype=torch.float64)
        self.outer = torch.zeros(num_fingers, width, width, dtype=torch.float64)

    def add(self, frames: torch.Tensor) -> None:
        """Accumulate ``frames`` ``(M, F, N, 3)``."""
        check_tensor("tactile frames", frames, (self.num_fingers, self.taxels, FORCE_AXES), batch_dims=1)
        x = frames.to(torch.float64).flatten(-2).transpose(0, 1)  # (M, F, N, 3) -> (F, M, 3N)
        self.count += x.shape[1]
        self.total += x.sum(1)
        self.outer += x.transpose(1, 2) @ x

    def finish(self, dim: int = PCA_DIM) -> TactilePCA:
        """The fitted ``TactilePCA`` keeping the top ``dim`` components of each finger."""
        width = self.taxels * FORCE_AXES
        if not 1 <= dim <= width:
            raise ValueError(f"tactile pca dim: expected 1 <= dim <= {width} (taxels x 3), got {dim}")
        if self.count < 2:
            raise ValueError(f"tactile pca: expected at least 2 frames to fit on, got {self.count}")
        mean = self.total / self.count
        cov = (self.outer - self.count * mean[:, :, None] * mean[:, None, :]) / (self.count - 1)
        values, vectors = torch.linalg.eigh(cov)  # ascending, per finger
        values, vectors = values.flip(-1).clamp_min(0.0), vectors.flip(-1).transpose(1, 2)  # (F, 3N), (F, 3N, 3N)
        top = vectors[:, :dim]
        pick = top.abs().argmax(-1, keepdim=True)
        top = top * torch.gather(top, -1, pick).sign()  # largest entry positive: a fixed sign per component
        pca = TactilePCA(self.num_fingers, self.taxels, dim)
        pca.set_basis(mean, top, values[:, :dim], values.sum(-1))
        return pca


def fit_tactile_pca(frames: Iterable[torch.Tensor], dim: int = PCA_DIM) -> TactilePCA:
    """Fit the per-finger PCA in one streaming pass over batches of pooled frames ``(n, F, N, 3)``
    (``data/rdp_windows.tactile_frames`` yields a split's); the first batch sets ``F`` and ``N``."""
    if isinstance(frames, torch.Tensor):  # iterating a tensor would yield single frames, not batches
        raise ValueError(f"tactile frames: expected an iterable of (n, F, N, 3) tensors, got one tensor of shape "
                         f"{tuple(frames.shape)}; pass [frames]")
    moments: PCAMoments | None = None
    for batch in frames:
        if moments is None:
            check_tensor("tactile frames", batch, (None, None, FORCE_AXES), batch_dims=1)
            moments = PCAMoments(batch.shape[1], batch.shape[2])
        moments.add(batch)
    if moments is None:
        raise ValueError("tactile frames: expected at least one (n, F, N, 3) batch to fit on, got none")
    return moments.finish(dim)


class TactilePCA(nn.Module):
    """A fitted per-finger PCA; its buffers travel with the policy's checkpoint.

    ``mean`` ``(F, 3N)``, ``components`` ``(F, D, 3N)`` (orthonormal rows, taxel-major ``t0x t0y t0z
    t1x ...``), ``component_std`` ``(F, D)`` (the training std of each projection, the square root of
    its eigenvalue), ``explained_variance_ratio`` ``(F, D)`` (each component's share of the finger's
    total variance) and ``fitted``.
    """

    mean: torch.Tensor
    components: torch.Tensor
    component_std: torch.Tensor
    explained_variance_ratio: torch.Tensor
    fitted: torch.Tensor

    def __init__(self, num_fingers: int, taxels: int, dim: int = PCA_DIM) -> None:
        super().__init__()
        self.num_fingers, self.taxels, self.dim = num_fingers, taxels, dim
        width = taxels * FORCE_AXES
        self.register_buffer("mean", torch.zeros(num_fingers, width))
        self.register_buffer("components", torch.zeros(num_fingers, dim, width))
        self.register_buffer("component_std", torch.ones(num_fingers, dim))
        self.register_buffer("explained_variance_ratio", torch.zeros(num_fingers, dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @property
    def features(self) -> int:
        """Width of ``embed``'s output, ``F * D`` (100 for five fingers at 20)."""
        return self.num_fingers * self.dim

    def set_basis(self, mean: torch.Tensor, components: torch.Tensor, variances: torch.Tensor,
                  total_variance: torch.Tensor) -> None:
        """Store a basis: ``mean`` ``(F, 3N)``, ``components`` ``(F, D, 3N)``, their ``variances``
        ``(F, D)`` and each finger's ``total_variance`` ``(F,)``."""
        self.mean.copy_(mean)
        self.components.copy_(components)
        self.component_std.copy_(variances.sqrt().clamp_min(STD_FLOOR))
        self.explained_variance_ratio.copy_(variances / total_variance.clamp_min(1e-12)[:, None])
        self.fitted.fill_(True)

    def explained_variance(self) -> torch.Tensor:
        """``(F,)``: the share of each finger's variance the kept components explain."""
        return self.explained_variance_ratio.sum(-1)

    def report(self) -> str:
        """One line for the training log: the explained variance of every finger."""
        shares = ", ".join(f"{v:.3f}" for v in self.explained_variance().tolist())
        return f"tactile pca: {self.dim} components per finger explain [{shares}] of each finger's variance"

    def transform(self, frames: torch.Tensor) -> torch.Tensor:
        """``(..., F, N, 3)`` taxel frames -> ``(..., F, D)`` projections onto each finger's basis."""
        if not bool(self.fitted):
            raise ValueError("tactile pca: not fitted; call fit_tactile_pca (or load a checkpoint) first")
        check_tensor("tactile frames", frames, (self.num_fingers, self.taxels, FORCE_AXES))
        x = frames.to(self.mean.dtype).flatten(-2) - self.mean  # (..., F, 3N)
        return torch.einsum("...fw,fdw->...fd", x, self.components)

    def embed(self, frames: torch.Tensor) -> torch.Tensor:
        """``(..., F, N, 3) -> (..., F * D)``: the projections in units of their training std."""
        return self.scale(self.transform(frames))

    def scale(self, projections: torch.Tensor) -> torch.Tensor:
        """``(..., F, D)`` projections -> ``(..., F * D)`` in units of their training std (finger-major)."""
        check_tensor("tactile pca projections", projections, (self.num_fingers, self.dim))
        return (projections / self.component_std).flatten(-2)
