"""The compute-bound limit of a PPO iteration: stepping at the raw limit plus the matrix products no
implementation can skip, each at the rate this machine reaches on its shapes.

An iteration of `horizon` steps on `num_envs` envs, a policy and a critic that are MLPs of the same
hidden widths, `epochs` passes over the batch in minibatches of `minibatch` rows, must at least:

- step every env `horizon` times (the stepping limit, measured elsewhere: `steps_per_s`);
- in the rollout, compute the policy's mean for every env at every step; the envs are split between
  `processes` processes that run side by side, so a step costs one forward pass over
  ceil(num_envs / processes) rows, in NumPy as the env processes do it;
- compute the critic's value of every collected observation (one forward pass over the rollout);
- in every minibatch step, the policy's and the critic's forward pass, and their backward pass: the
  weight gradient of every layer and the input gradient of every layer but the first.

Everything else (activations, the loss, Adam, GAE, the normaliser) is left out, so the limit is
faster than any implementation can be: a fraction of it is a lower bound on how close one comes.
Each product's time is measured here (`time_product`): a tight loop of the product into a
preallocated output, the best of several repeats; the update's in torch on one thread or on all
threads, whichever is faster; the rollout's in NumPy on one thread (one per env process). A product
C = A B can as well be computed as its transpose C^T = B^T A^T, and a library's speed on a shape
depends on which (a thin [1024, 64] @ [64, 3] takes several times [3, 64] @ [64, 1024] here), so
each is timed in both layouts and the faster counts: the limit is what the best layout allows.
An evaluation job's floor (`evaluation_products`) is its physics at the raw limit plus the policy's
forward pass of every stream at every step, on the job's one thread.
Pure functions but the timing ones.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

Shape = tuple[int, int, int]
"""a matrix product (m, k, n): [m, k] @ [k, n]"""


@dataclass(frozen=True)
class Product:
    """`count` products of one shape per iteration, computed by `library` ("torch" or "numpy")."""

    part: str
    """"rollout policy", "rollout values" or "update\""""
    shape: Shape
    count: int
    library: str


def layer_widths(obs_dim: int, out_dim: int, hidden: Sequence[int]) -> list[tuple[int, int]]:
    """(inputs, outputs) of each linear layer of an MLP: obs_dim -> hidden... -> out_dim."""
    widths = [obs_dim, *hidden, out_dim]
    return list(itertools.pairwise(widths))


def forward_shapes(rows: int, layers: Sequence[tuple[int, int]]) -> list[Shape]:
    """The products of a forward pass over `rows` inputs: [rows, k] @ [k, n] per layer."""
    return [(rows, k, n) for k, n in layers]


def backward_shapes(rows: int, layers: Sequence[tuple[int, int]]) -> list[Shape]:
    """The products of a backward pass over `rows` inputs: per layer the weight gradient
    [k, rows] @ [rows, n], and for every layer but the first the input gradient [rows, n] @ [n, k]."""
    shapes = [(k, rows, n) for k, n in layers]
    shapes += [(rows, n, k) for k, n in layers[1:]]
    return shapes


def iteration_products(
    *,
    obs_dim: int,
    act_dim: int,
    hidden: Sequence[int],
    num_envs: int,
    horizon: int,
    minibatch: int,
    epochs: int,
    processes: int,
) -> list[Product]:
    """Every matrix product one PPO iteration cannot skip (the module's list), by shape and count."""
    if min(obs_dim, act_dim, num_envs, horizon, minibatch, epochs, processes) < 1:
        raise ValueError("every dimension and count must be positive")
    policy = layer_widths(obs_dim, act_dim, hidden)
    critic = layer_widths(obs_dim, 1, hidden)
    batch = num_envs * horizon
    minibatch = min(minibatch, batch)
    steps = epochs * (batch // minibatch)
    rows_per_process = math.ceil(num_envs / processes)
    products: list[Product] = []

    def add(part: str, shapes: Sequence[Shape], count: int, library: str) -> None:
        products.extend(Product(part, s, count, library) for s in shapes)

    add("rollout policy", forward_shapes(rows_per_process, policy), horizon, "numpy")
    add("rollout values", forward_shapes(batch, critic), 1, "torch")
    for layers in (policy, critic):
        add("update", forward_shapes(minibatch, layers), steps, "torch")
        add("update", backward_shapes(minibatch, layers), steps, "torch")
    return products


def evaluation_products(
    *, obs_dim: int, act_dim: int, hidden: Sequence[int], streams: int, steps: int, library: str
) -> list[Product]:
    """The products an evaluation job of `streams` streams (S snapshots x E seeds) cannot skip over
    `steps` steps: each step, every stream's policy mean. Each snapshot has its own weights, so the job
    computes S products of [E, k] @ [k, n] a layer; they are counted as one [S E, k] @ [k, n], which
    does the same work and runs no slower than S smaller ones (so the floor stays a floor)."""
    if min(obs_dim, act_dim, streams, steps) < 1:
        raise ValueError("every dimension and count must be positive")
    shapes = forward_shapes(streams, layer_widths(obs_dim, act_dim, hidden))
    return [Product("evaluation policy", shape, steps, library) for shape in shapes]


def flops(products: Sequence[Product]) -> float:
    """Floating-point operations of the products: 2 m k n each."""
    return float(sum(2 * m * k * n * p.count for p in products for m, k, n in [p.shape]))


def floor_seconds(
    products: Sequence[Product], seconds_per_product: dict[tuple[Shape, str], float]
) -> dict[str, float]:
    """Seconds per iteration of each part at the measured time of each (shape, library)."""
    parts: dict[str, float] = {}
    for p in products:
        parts[p.part] = parts.get(p.part, 0.0) + p.count * seconds_per_product[(p.shape, p.library)]
    return parts


def compute_limit(steps_per_iteration: int, stepping_limit: float, matmul_s: float) -> float:
    """Env steps/s of an iteration that steps at `stepping_limit` and spends `matmul_s` on products."""
    return steps_per_iteration / (steps_per_iteration / stepping_limit + matmul_s)


# --- timing (the only impure part) --------------------------------------------------------------------


LAYOUTS = ("direct", "transposed")
"""C = A B as [m, k] @ [k, n], or as its transpose B^T A^T: [n, k] @ [k, m] (operands contiguous)."""


def time_product(
    shape: Shape,
    library: str,
    *,
    threads: int,
    layout: str = "direct",
    min_s: float = 0.05,
    repeats: int = 5,
) -> float:
    """Seconds per product of `shape` in `library` with `threads` threads, in `layout` (`LAYOUTS`):
    loops of at least `min_s`, the best of `repeats` (float32, as the training job computes)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}")
    m, k, n = shape
    if layout == "transposed":
        m, n = n, m
    if library == "torch":
        import torch

        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            a, b = torch.randn(m, k), torch.randn(k, n)
            out = torch.empty(m, n)

            def once() -> None:
                torch.mm(a, b, out=out)

            return _best(once, min_s, repeats)
        finally:
            torch.set_num_threads(before)
    if library == "numpy":
        import numpy as np

        rng = np.random.default_rng(0)
        x = rng.standard_normal((m, k)).astype(np.float32)
        w = rng.standard_normal((k, n)).astype(np.float32)
        y = np.empty((m, n), dtype=np.float32)

        def once_np() -> None:
            np.matmul(x, w, out=y)

        return _best(once_np, min_s, repeats)
    raise ValueError(f"unknown library {library!r}")


def _best(call: Callable[[], None], min_s: float, repeats: int) -> float:
    for _ in range(10):  # warm the caches and the thread pool
        call()
    loops = 1
    while True:  # loops per repeat, so that one repeat takes at least min_s
        t0 = time.perf_counter()
        for _ in range(loops):
            call()
        if time.perf_counter() - t0 >= min_s:
            break
        loops *= 2
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            call()
        best = min(best, (time.perf_counter() - t0) / loops)
    return best


def measure(
    products: Sequence[Product], *, threads: int, timer: Callable[..., float] = time_product
) -> dict[tuple[Shape, str], float]:
    """The time of each distinct (shape, library), the fastest of its layouts: torch's on one thread
    or on `threads`, whichever is faster for the shape; NumPy's on one (each env process computes its
    own share of the rollout). `timer` is `time_product`'s signature (a stand-in for tests).

    Not measured: small products that run no faster on two threads than on one could run two at a
    time in two processes, as the update's policy and critic steps do. Two Python threads do not
    show it (each ~10 us product then waits for the GIL: 64^3 took 2.7x its time alone); it would
    lower Hopper's floor by at most ~0.02 s an iteration (its products under ~25 us a step)."""
    timed: dict[tuple[Shape, str], float] = {}
    for p in products:
        key = (p.shape, p.library)
        if key in timed:
            continue
        counts = sorted({1, threads}) if p.library == "torch" else [1]
        timed[key] = min(
            timer(p.shape, p.library, threads=t, layout=layout) for t in counts for layout in LAYOUTS
        )
    return timed
