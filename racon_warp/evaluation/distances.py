"""FID and MultiModality between sets of window embeddings (torch, float64, any device).

Both work in the *standardised* embedding space of a real reference: each of the 45 features
minus the reference's mean, divided by the reference's standard deviation (floored at
``std_floor`` so that a feature that is constant in the data cannot divide by zero), so that
features in m, m/s and rad/s weigh alike.

- FID: the Fréchet distance between Gaussians fitted to two sets,
  ``|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a^1/2 S_b S_a^1/2)^1/2)``.
- FID floor (the Real Motion row): the FID of bootstrap resamples of a real set against the set
  itself, the estimator's finite-sample floor at the set's size (:func:`fid_floor`).
- MultiModality: the mean Euclidean distance between two windows that share a condition. Motion
  windows carry no command in the data, so the condition is the window's own mean horizontal
  root speed, binned (``speed_bin`` m/s): "how different are two motions at the same speed".
  The mean over bins is weighted by the windows in each bin; at most ``max_per_bin`` windows per
  bin are drawn (seeded) and all their pairs are used.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import RaconError


@dataclass(frozen=True, kw_only=True)
class DistanceConfig:
    std_floor: float = 1e-2
    """Floor of the reference's per-feature standard deviation (feature units: m, m/s, rad/s)."""
    speed_bin: float = 0.5
    """MultiModality condition: width of the window-speed bins [m/s]."""
    max_per_bin: int = 256
    """MultiModality: windows drawn per speed bin (all pairs of them are compared)."""
    floor_draws: int = 100
    """FID floor: bootstrap resamples of the real windows (their mean FID and 5-95 % interval)."""

    def __post_init__(self):
        if not self.std_floor > 0:
            raise RaconError(f"DistanceConfig.std_floor must be > 0, got {self.std_floor}")
        if not self.speed_bin > 0:
            raise RaconError(f"DistanceConfig.speed_bin must be > 0, got {self.speed_bin}")
        if self.max_per_bin < 2:
            raise RaconError(f"DistanceConfig.max_per_bin must be >= 2, got {self.max_per_bin}")
        if self.floor_draws < 2:
            raise RaconError(f"DistanceConfig.floor_draws must be >= 2, got {self.floor_draws}")


@dataclass(kw_only=True)
class Standardiser:
    """Per-feature affine map fitted on a real reference."""

    mean: torch.Tensor
    """Reference mean, float64 (D,)."""
    std: torch.Tensor
    """Reference standard deviation, floored, float64 (D,)."""

    @classmethod
    def fit(
        cls, x: torch.Tensor, weights: torch.Tensor | None = None, std_floor: float = DistanceConfig.std_floor
    ) -> Standardiser:
        """From reference samples x (n, D), optionally weighted (n,) (weights need not sum to 1)."""
        mean, cov = gaussian_stats(x, weights)
        return cls(mean=mean, std=torch.diagonal(cov).clamp_min(0).sqrt().clamp_min(std_floor))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x.to(torch.float64) - self.mean) / self.std


def gaussian_stats(x: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (D,) and covariance (D, D) (normalised by the total weight, not n - 1) of samples
    x (n, D), each weighted by ``weights`` (n,) >= 0 (None: equally), float64."""
    x = x.to(torch.float64)
    if x.dim() != 2 or x.shape[0] == 0:
        raise RaconError(f"gaussian_stats needs samples of shape (n >= 1, D), got {tuple(x.shape)}")
    w = torch.ones(x.shape[0], dtype=torch.float64, device=x.device) if weights is None else weights.to(x)
    if tuple(w.shape) != (x.shape[0],):
        raise RaconError(f"weights must have shape ({x.shape[0]},), got {tuple(w.shape)}")
    w = w / w.sum()
    mean = w @ x
    centred = x - mean
    return mean, (centred * w[:, None]).T @ centred


def frechet_distance(
    mean_a: torch.Tensor, cov_a: torch.Tensor, mean_b: torch.Tensor, cov_b: torch.Tensor
) -> torch.Tensor:
    """Fréchet distance between N(mean_a, cov_a) and N(mean_b, cov_b); means (..., D), covariances
    (..., D, D) symmetric PSD (rank-deficient ones are fine), leading dimensions broadcast (a batch
    of b against one a). Float64 of the broadcast leading shape (0-d for single Gaussians)."""
    evals, evecs = torch.linalg.eigh(cov_a)
    sqrt_a = (evecs * evals.clamp_min(0).sqrt()[..., None, :]) @ evecs.mT
    middle = sqrt_a @ cov_b @ sqrt_a
    middle = 0.5 * (middle + middle.mT)
    trace_sqrt = torch.linalg.eigvalsh(middle).clamp_min(0).sqrt().sum(-1)
    traces = torch.diagonal(cov_a, dim1=-2, dim2=-1).sum(-1) + torch.diagonal(cov_b, dim1=-2, dim2=-1).sum(-1)
    distance = ((mean_a - mean_b) ** 2).sum(-1) + traces - 2 * trace_sqrt
    return distance.clamp_min(0.0)  # >= 0 exactly; round-off makes equal sets come out at -1e-13


def fid(
    generated: torch.Tensor,
    real: torch.Tensor,
    *,
    generated_weights: torch.Tensor | None = None,
    real_weights: torch.Tensor | None = None,
    standardiser: Standardiser | None = None,
    config: DistanceConfig = DistanceConfig(),
) -> torch.Tensor:
    """FID of ``generated`` (n, D) against ``real`` (m, D) in ``standardiser``'s space (None: the
    real set's own). Optional weights (n,), (m,) weigh the samples (a mixture of databases in
    given proportions). NaN when either set has fewer than 2 samples. 0-d float64."""
    if generated.shape[0] < 2 or real.shape[0] < 2:
        return torch.tensor(float("nan"), dtype=torch.float64, device=real.device)
    z = standardiser if standardiser is not None else Standardiser.fit(real, real_weights, config.std_floor)
    mean_r, cov_r = gaussian_stats(z(real), real_weights)
    mean_g, cov_g = gaussian_stats(z(generated), generated_weights)
    return frechet_distance(mean_g, cov_g, mean_r, cov_r)


FLOOR_PERCENTILES = (5.0, 95.0)
"""Percentiles of the bootstrap draws reported as the FID floor's interval."""
FLOOR_CHUNK_ELEMENTS = 1 << 24
"""Bound on the intermediate of the floor's covariances [elements] (128 MB in float64)."""


def fid_floor(
    real: torch.Tensor,
    *,
    weights: torch.Tensor | None = None,
    strata: torch.Tensor | None = None,
    seed: int = 0,
    config: DistanceConfig = DistanceConfig(),
) -> torch.Tensor:
    """FID of ``config.floor_draws`` bootstrap resamples of ``real`` (m, D) against ``real``
    itself, in its standardised space: what a sample of real motion of the same size scores, the
    estimator's finite-sample floor. Each draw takes, within each stratum (``strata`` (m,) long,
    e.g. the database of each window; None: one), as many samples as the stratum holds,
    uniformly with replacement (``torch.randint`` of a generator seeded with ``seed``, stratum
    by stratum in increasing order, one (floor_draws, stratum size) draw each); a drawn sample
    keeps its weight (``weights`` (m,), a mixture's proportions, which every draw therefore
    keeps). Float64 (floor_draws,), NaN when m < 2."""
    m = real.shape[0]
    base = torch.ones(m, dtype=torch.float64) if weights is None else weights.detach().to("cpu", torch.float64)
    strata = torch.zeros(m, dtype=torch.long) if strata is None else strata.detach().to("cpu", torch.long)
    if tuple(base.shape) != (m,) or tuple(strata.shape) != (m,):
        raise RaconError(
            f"weights and strata must have shape ({m},), got {tuple(base.shape)} and {tuple(strata.shape)}"
        )
    if m < 2:
        return torch.full((config.floor_draws,), float("nan"), dtype=torch.float64, device=real.device)
    z = Standardiser.fit(real, base.to(real.device), config.std_floor)(real)
    mean_r, cov_r = gaussian_stats(z, base)
    generator = torch.Generator().manual_seed(seed)  # CPU: the same draws on every device
    counts = torch.zeros(config.floor_draws, m, dtype=torch.float64)  # times each sample is drawn, per draw
    for s in torch.unique(strata).tolist():
        idx = torch.nonzero(strata == s).flatten()
        picks = idx[torch.randint(len(idx), (config.floor_draws, len(idx)), generator=generator)]
        counts.scatter_add_(1, picks, torch.ones(picks.shape, dtype=torch.float64))
    w = base * counts
    w = (w / w.sum(1, keepdim=True)).to(z.device)  # (draws, m)
    mean = w @ z  # (draws, D)
    chunk = max(1, FLOOR_CHUNK_ELEMENTS // z.numel())  # draws per einsum, which holds (chunk, m, D)
    second = torch.cat([torch.einsum("km,md,me->kde", w[k : k + chunk], z, z) for k in range(0, len(w), chunk)])
    return frechet_distance(mean_r, cov_r, mean, second - mean[:, :, None] * mean[:, None, :])


def multimodality(
    embedding: torch.Tensor,
    speed: torch.Tensor,
    standardiser: Standardiser,
    *,
    seed: int = 0,
    config: DistanceConfig = DistanceConfig(),
) -> torch.Tensor:
    """Mean distance between two standardised windows of the same speed bin.

    embedding (n, D); speed (n,) [m/s] mean horizontal root speed of each window. NaN when no bin
    holds two windows. 0-d float64.
    """
    if embedding.shape[0] != speed.shape[0]:
        raise RaconError(
            f"embedding ({embedding.shape[0]}) and speed ({speed.shape[0]}) must have one entry per window"
        )
    z = standardiser(embedding)
    bins = torch.floor(speed.to(torch.float64) / config.speed_bin).long()
    generator = torch.Generator().manual_seed(seed)  # CPU: the same draws on every device
    total, weight = torch.zeros((), dtype=torch.float64, device=z.device), 0
    for b in torch.unique(bins).tolist():
        members = torch.nonzero(bins == b).flatten()
        if len(members) < 2:
            continue
        if len(members) > config.max_per_bin:
            members = members[
                torch.randperm(len(members), generator=generator)[: config.max_per_bin].to(members.device)
            ]
        d = torch.cdist(z[members], z[members])
        k = len(members)
        pair_mean = d.sum() / (k * (k - 1))
        n_bin = int((bins == b).sum())
        total += n_bin * pair_mean
        weight += n_bin
    return total / weight if weight else torch.tensor(float("nan"), dtype=torch.float64, device=z.device)
