"""Running observation standardisation (thesis Eq. 5.3), as Baselines' `RunningMeanStd`."""

from __future__ import annotations

import numpy as np
import torch

OBS_CLIP = 5.0
"""Standardised observations are clipped to ±OBS_CLIP (ζ in Eq. 5.3)."""

VAR_EPSILON = 1e-8
"""Added to the variance before the square root, so constant features do not divide by zero."""


def standardize(
    obs: np.ndarray,
    mean: np.ndarray,
    scale: np.ndarray,
    low: float | np.ndarray,
    high: float | np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """clip((obs - mean) / scale, low, high), into `out` if given: the one definition of how a policy
    sees an observation (`RunningMeanStd.normalize`, evaluation's `StackedPolicies`; the collect
    loop's `NumpyActor` inlines these three ops). np.clip as maximum then minimum: the same op, and
    np.clip's Python wrapper costs more than it."""
    result = np.subtract(obs, mean, out=out)
    np.divide(result, scale, out=result)
    return np.minimum(np.maximum(result, low, out=result), high, out=result)


class RunningMeanStd:
    """Mean and variance over every observation seen so far, in float64.

    Batches are merged with the parallel-variance formula (Chan et al. 1979), so the result equals the
    statistics of all batches concatenated, whatever their sizes. `count` starts at a tiny `epsilon`
    (Baselines does the same) so the first batch defines the statistics almost alone.
    """

    def __init__(self, shape: int | tuple[int, ...], epsilon: float = 1e-4) -> None:
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = float(epsilon)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.mean.shape

    @property
    def scale(self) -> np.ndarray:
        """sqrt(var + VAR_EPSILON): what `normalize` divides by (a new array)."""
        return np.sqrt(self.var + VAR_EPSILON)

    def update(self, batch: np.ndarray) -> None:
        """Merge a batch of observations, shaped [B, *shape]."""
        batch = np.asarray(batch, dtype=np.float64).reshape(-1, *self.shape)
        batch_count = batch.shape[0]
        if batch_count == 0:
            return
        batch_mean = batch.mean(axis=0)
        batch_var = batch.var(axis=0)
        total = self.count + batch_count
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.mean = self.mean + delta * batch_count / total
        self.var = m2 / total
        self.count = total

    def copy(self) -> RunningMeanStd:
        """An independent copy (the statistics as they are now)."""
        rms = RunningMeanStd(self.shape)
        rms.mean, rms.var, rms.count = self.mean.copy(), self.var.copy(), self.count
        return rms

    def normalize(self, obs: np.ndarray, clip: float = OBS_CLIP, out: np.ndarray | None = None) -> np.ndarray:
        """clip((obs - mean) / sqrt(var + 1e-8), ±clip) for obs [..., *shape]; into `out` if given."""
        return standardize(obs, self.mean, self.scale, -clip, clip, out)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {
            "mean": torch.from_numpy(self.mean.copy()),
            "var": torch.from_numpy(self.var.copy()),
            "count": torch.tensor([self.count], dtype=torch.float64),
        }

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> RunningMeanStd:
        mean = tensors["mean"].to(torch.float64).numpy().copy()
        rms = cls(mean.shape)
        rms.mean = mean
        rms.var = tensors["var"].to(torch.float64).numpy().copy()
        rms.count = float(tensors["count"].item())
        return rms
