"""workers.algos.adam.Adam against torch.optim.Adam: the same bits step by step, the same state_dict,
each loading the other's state, refusals that change nothing, and no torch._dynamo import."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from workers.algos.adam import Adam
from workers.algos.common import ADAM_BETAS, ADAM_EPS
from workers.snapshot import load_optimizer_state, optimizer_state

ROOT = Path(__file__).resolve().parents[1]
Params = list[torch.nn.Parameter]


def twin_params(seed: int) -> tuple[Params, Params]:
    """Two equal lists of parameters of several shapes (a matrix, a vector, a scalar)."""
    g = torch.Generator().manual_seed(seed)
    shapes = [(7, 5), (5,), (3, 7), ()]
    values = [torch.randn(s, generator=g) for s in shapes]
    return (
        [torch.nn.Parameter(v.clone()) for v in values],
        [torch.nn.Parameter(v.clone()) for v in values],
    )


def torch_adam(params: Params, lr: float = 3e-4) -> torch.optim.Adam:
    return torch.optim.Adam(params, lr=lr, betas=ADAM_BETAS, eps=ADAM_EPS, foreach=True)


def ours(params: Params, lr: float = 3e-4) -> Adam:
    return Adam(params, lr=lr, betas=ADAM_BETAS, eps=ADAM_EPS)


def step_both(a: Adam, b: torch.optim.Adam, pa: Params, pb: Params, k: int) -> None:
    """Step k: the same gradients into both (parameter 1 has none on every third step)."""
    g = torch.Generator().manual_seed(1000 + k)
    a.zero_grad()
    b.zero_grad()
    for i, (x, y) in enumerate(zip(pa, pb, strict=True)):
        if i == 1 and k % 3 == 0:
            continue
        grad = torch.randn(x.shape, generator=g) * 10.0 ** (k % 5 - 2)
        x.grad, y.grad = grad.clone(), grad.clone()
    a.step()
    b.step()


def assert_same(a: Adam, b: torch.optim.Adam, pa: Params, pb: Params) -> None:
    for x, y in zip(pa, pb, strict=True):
        assert torch.equal(x, y)
        sa, sb = a.state.get(x, {}), b.state.get(y, {})
        assert sa.keys() == sb.keys()
        for key in sa:
            assert sa[key].dtype == sb[key].dtype and torch.equal(sa[key], sb[key]), key


def test_steps_are_torch_adams_to_the_bit() -> None:
    pa, pb = twin_params(0)
    a, b = ours(pa), torch_adam(pb)
    for k in range(60):
        if k == 30:  # the lr changes as the trainer's schedule changes it
            a.param_groups[0]["lr"] = b.param_groups[0]["lr"] = 1e-3
        step_both(a, b, pa, pb, k)
        assert_same(a, b, pa, pb)
    assert float(a.state[pa[0]]["step"]) == 60.0
    assert float(a.state[pa[1]]["step"]) == 40.0  # skipped where it had no gradient


def test_through_autograd_as_the_update_uses_it() -> None:
    g = torch.Generator().manual_seed(3)
    net_a = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    net_b = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    net_b.load_state_dict(net_a.state_dict())
    a, b = ours(list(net_a.parameters())), torch_adam(list(net_b.parameters()))
    for _ in range(20):
        x = torch.randn(16, 4, generator=g)
        for net, opt in ((net_a, a), (net_b, b)):
            opt.zero_grad()
            net(x).square().mean().backward()
            opt.step()
    assert_same(a, b, list(net_a.parameters()), list(net_b.parameters()))


def test_state_dict_is_torchs_layout() -> None:
    pa, pb = twin_params(1)
    a, b = ours(pa), torch_adam(pb)
    assert json.dumps(a.state_dict()["param_groups"]) == json.dumps(b.state_dict()["param_groups"])
    for k in range(4):
        step_both(a, b, pa, pb, k + 1)  # every parameter has state after the first of these
    sa, sb = a.state_dict(), b.state_dict()
    assert json.dumps(sa["param_groups"]) == json.dumps(sb["param_groups"])
    assert list(sa["state"]) == list(sb["state"])
    # what a snapshot stores: the same names, tensors and metadata
    (ta, ma), (tb, mb) = optimizer_state(a), optimizer_state(b)
    assert ma == mb
    assert ta.keys() == tb.keys() and all(torch.equal(ta[n], tb[n]) for n in ta)


@pytest.mark.parametrize("direction", ["torch into ours", "ours into torch"])
def test_each_loads_the_others_state_and_goes_on_equal(direction: str) -> None:
    pa, pb = twin_params(2)
    a, b = ours(pa), torch_adam(pb)
    for k in range(7):
        step_both(a, b, pa, pb, k)
    # a fresh optimizer of the other kind over copies of the parameters, loaded from a snapshot
    qa, qb = twin_params(2)
    with torch.no_grad():
        for q, p in zip([*qa, *qb], [*pa, *pb], strict=True):
            q.copy_(p)
    fresh_a, fresh_b = ours(qa, lr=1.0), torch_adam(qb, lr=1.0)
    if direction == "torch into ours":
        load_optimizer_state(fresh_a, *optimizer_state(b))
        load_optimizer_state(fresh_b, *optimizer_state(b))
    else:
        load_optimizer_state(fresh_b, *optimizer_state(a))
        load_optimizer_state(fresh_a, *optimizer_state(a))
    assert fresh_a.param_groups[0]["lr"] == 3e-4  # the saved hyperparameters replace the live ones
    for k in range(7, 15):
        step_both(fresh_a, fresh_b, qa, qb, k)
        step_both(a, b, pa, pb, k)
    assert_same(fresh_a, fresh_b, qa, qb)
    assert_same(a, fresh_b, pa, qb)


def test_bad_state_is_refused_and_changes_nothing() -> None:
    pa, pb = twin_params(4)
    a, b = ours(pa), torch_adam(pb)
    step_both(a, b, pa, pb, 1)
    before = {k: v.clone() for k, v in a.state[pa[0]].items()}
    short = torch_adam(twin_params(4)[0][:-1])
    with pytest.raises(ValueError, match="size"):
        a.load_state_dict(short.state_dict())
    amsgrad = torch.optim.Adam(twin_params(4)[0], lr=1e-3, amsgrad=True)
    with pytest.raises(ValueError, match="amsgrad"):
        a.load_state_dict(amsgrad.state_dict())
    decay = torch.optim.Adam(twin_params(4)[0], lr=1e-3, weight_decay=0.1)
    with pytest.raises(ValueError, match="weight_decay"):
        a.load_state_dict(decay.state_dict())
    assert a.param_groups[0]["lr"] == 3e-4
    assert all(torch.equal(a.state[pa[0]][k], v) for k, v in before.items())


def test_bad_construction_is_refused() -> None:
    p = torch.nn.Parameter(torch.zeros(3))
    with pytest.raises(ValueError, match="empty"):
        Adam([], lr=1e-3)
    with pytest.raises(ValueError, match="more than once"):
        Adam([p, p], lr=1e-3)
    with pytest.raises(ValueError, match="leaf"):
        Adam([p * 2], lr=1e-3)
    with pytest.raises(ValueError, match="invalid"):
        Adam([p], lr=-1.0)
    with pytest.raises(ValueError, match="None only"):
        Adam([p], lr=1e-3).zero_grad(set_to_none=False)


SCRIPT = textwrap.dedent(
    """
    import importlib.abc, os, sys, tempfile

    class Marker(importlib.abc.MetaPathFinder):
        # forked env processes inherit it: an import of torch._dynamo anywhere leaves a file
        def find_spec(self, name, path, target=None):
            if name == "torch._dynamo":
                open(os.path.join(sys.argv[2], f"dynamo-{os.getpid()}"), "w").close()
            return None

    sys.meta_path.insert(0, Marker())
    from workers.config import TrainConfig
    from workers.train import Trainer

    # 16 envs: two env groups, so the critic's update runs in the forked env process
    config = TrainConfig(algorithm=sys.argv[1], num_envs=16, horizon=16, batch_size=8, epochs=1,
                         total_timesteps=512, snapshot_every=1)
    with tempfile.TemporaryDirectory() as store:
        with Trainer(config, "file://" + store) as trainer:
            trainer.run_iterations(2)
    """
)


@pytest.mark.parametrize("algorithm", ["ppo", "acc-rarl"])
def test_training_never_imports_torch_dynamo(algorithm: str, tmp_path: Path) -> None:
    """torch.optim's base class imports torch._dynamo on first use (1.5 s or more of a fresh
    process); training with this Adam, in the trainer's process and its env processes, snapshots
    included, must not."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ORCH_ENV_THREADS": "2"}
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, algorithm, str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []
