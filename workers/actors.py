"""Policies as the collect loop runs them: numpy, no torch, one small batch of envs at a time.

The collect loop (`workers.envgroups`) runs in forked env processes, so it takes a policy as plain
arrays (`ActorParams`, picklable, a few KiB) and computes its actions with numpy into preallocated
buffers: a GaussianPolicy's sample `mean(normalise(obs)) + std * noise`, the normalisation exactly as
`normalizer.standardize` does it, the MLP in float32 like the torch module. What it runs is declared
in `NumpyActor.SUPPORTS` (see `workers.algos.policy_spec`) and checked when it is built.

Batch invariance: BLAS may compute one row of a matmul differently depending on how many rows the
call has, so actions are always computed in the same fixed groups of envs (`workers.envgroups`), and
a rollout does not depend on how many processes step it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from workers.algos.policy_spec import Supports, UnsupportedPolicyError


def _relu(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    return np.maximum(x, np.float32(0.0), out=out)


_ACTIVATIONS: dict[str, Callable[..., np.ndarray]] = {"tanh": np.tanh, "relu": _relu}


class ActorParams(NamedTuple):
    """A Gaussian MLP policy, its observation normaliser, and the action columns it fills."""

    weights: tuple[np.ndarray, ...]
    """per linear layer, float32 [in, out] (the torch weight transposed), C-contiguous"""
    biases: tuple[np.ndarray, ...]
    """per linear layer, float32 [out]"""
    std: np.ndarray
    """float32 [act_dim]: exp(log_std)"""
    obs_mean: np.ndarray
    """float64 [obs_dim]"""
    obs_scale: np.ndarray
    """float64 [obs_dim]: sqrt(var + eps), the normaliser's divisor"""
    obs_clip: float
    first_column: int
    """the actor's actions are columns first_column : first_column + act_dim of the env's action"""
    activation: str = "tanh"
    """of the hidden layers (`PolicySpec.activation`)"""

    @property
    def act_dim(self) -> int:
        return int(self.std.shape[0])


class NumpyActor:
    """`ActorParams` with the scratch buffers for batches of `rows` observations."""

    SUPPORTS = Supports("NumpyActor", activations=tuple(_ACTIVATIONS))

    def __init__(self, params: ActorParams, rows: int) -> None:
        if params.activation not in _ACTIVATIONS:
            raise UnsupportedPolicyError(f"NumpyActor has no {params.activation!r} activation")
        self._activation = _ACTIVATIONS[params.activation]
        self.params = params
        self.columns = slice(params.first_column, params.first_column + params.act_dim)
        obs_dim = params.obs_mean.shape[0]
        self._x64 = np.empty((rows, obs_dim), dtype=np.float64)
        self._x32 = np.empty((rows, obs_dim), dtype=np.float32)
        self._hidden = [np.empty((rows, w.shape[1]), dtype=np.float32) for w in params.weights[:-1]]
        self._scaled_noise = np.empty((rows, params.act_dim), dtype=np.float32)
        # the clip bounds as 0-d arrays: numpy converts a Python float on every call otherwise
        self._clip_low = np.asarray(-params.obs_clip, dtype=np.float64)
        self._clip_high = np.asarray(params.obs_clip, dtype=np.float64)

    def sample(self, obs: np.ndarray, noise: np.ndarray, out: np.ndarray) -> None:
        """out = mean(normalise(obs)) + std * noise. Shapes: obs [K, obs_dim] float64, noise and out
        [K, act_dim] float32, K = the `rows` this actor was built for."""
        self.mean(obs, out)
        np.add(out, self.scale_noise(noise, self._scaled_noise), out=out)

    def scale_noise(self, noise: np.ndarray, out: np.ndarray) -> np.ndarray:
        """std * noise into `out` (any leading shape, act_dim last): `sample`'s term, which a collect
        loop computes for its whole rollout at once, then adds to `mean` step by step."""
        return np.multiply(noise, self.params.std, out=out)

    def mean(self, obs: np.ndarray, out: np.ndarray) -> None:
        """out = mean(normalise(obs)); obs [K, obs_dim] float64, out [K, act_dim] float32."""
        p, x64, activation = self.params, self._x64, self._activation
        # normalizer.standardize's ops, inlined (a call per step costs more than they do)
        np.subtract(obs, p.obs_mean, out=x64)
        np.divide(x64, p.obs_scale, out=x64)
        np.minimum(np.maximum(x64, self._clip_low, out=x64), self._clip_high, out=x64)
        x: np.ndarray = self._x32
        x[:] = x64
        for w, b, h in zip(p.weights[:-1], p.biases[:-1], self._hidden, strict=True):
            np.matmul(x, w, out=h)
            np.add(h, b, out=h)
            activation(h, out=h)
            x = h
        np.matmul(x, p.weights[-1], out=out)
        np.add(out, p.biases[-1], out=out)
