"""`tanh_kernel`: the hand-written update's hidden activations by torch's kernel (the default, orch's
numbers to the bit) or numpy's SIMD one. Either kernel keeps the update within rounding of the
autograd reference, the critic's placement (thread, env process) still changes no bit, and the key
reaches the update from a grid."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from orchestrator.errors import SpecError
from orchestrator.grid.spec import parse_grid
from tests.test_manual_update import (
    assert_bit_identical,
    assert_close_rel,
    batch_for,
    learner,
    outcome,
    params_of,
    update,
)
from workers.algos import manual_update, networks, ppo, update_parallel
from workers.algos.flat_buffers import FlatAdam, Workspace, first_linear
from workers.algos.networks import forward_with
from workers.algos.update import UpdateSettings
from workers.config import TANH_KERNELS, TrainConfig, recorded_config
from workers.train import Trainer


def _forward(kernel: str, policy, obs: torch.Tensor):
    """TanhMLP's forward of `policy` on `obs` with `kernel`: the output, each hidden layer, the MLP
    and its input (a ones column appended)."""
    params = list(policy.parameters())
    linears = manual_update.tanh_linears(policy.mean_net)
    with torch.inference_mode():
        flat = FlatAdam(params, torch.optim.Adam(params), 1, [first_linear(policy.mean_net)])
        mlp = manual_update.TanhMLP(linears, flat, Workspace(), obs.shape[0], True, tanh_kernel=kernel)
        x = torch.ones(obs.shape[0], obs.shape[1] + 1)
        x[:, :-1] = obs
        out = mlp.forward(x).clone()
        return out, [h.clone() for h in mlp.hidden], mlp, x


@pytest.mark.parametrize("kernel", TANH_KERNELS)
def test_each_hidden_layer_is_the_kernels_tanh_of_its_preactivation(kernel: str) -> None:
    policy, _, _ = learner(3)
    obs = 3 * torch.randn(257, 11, generator=torch.Generator().manual_seed(1))
    _, hidden, mlp, x = _forward(kernel, policy, obs)
    linears = manual_update.tanh_linears(policy.mean_net)
    with torch.inference_mode():
        pre = torch.mm(x, mlp.first)
        for k, h in enumerate(hidden):
            if kernel == "torch":
                expected = torch.tanh(pre)
            else:
                expected = torch.from_numpy(np.tanh(pre.numpy()))
            assert torch.equal(h, expected), k
            if k + 1 < len(hidden):
                pre = torch.addmm(linears[k + 1].bias, h, linears[k + 1].weight.t())


def test_the_kernels_differ_in_the_last_bit_only() -> None:
    policy, _, _ = learner(3)
    obs = 3 * torch.randn(512, 11, generator=torch.Generator().manual_seed(2))
    (_, torch_hidden, *_), (_, numpy_hidden, *_) = (_forward(k, policy, obs) for k in ("torch", "numpy"))
    first_t, first_n = torch_hidden[0].numpy(), numpy_hidden[0].numpy()  # the same pre-activations
    ulps = np.abs(first_t.view(np.int32).astype(np.int64) - first_n.view(np.int32).astype(np.int64))
    assert ulps.max() <= 1
    assert 0 < np.count_nonzero(ulps)  # the key changes something


def test_an_unknown_kernel_is_refused() -> None:
    policy, critic, _ = learner(3)
    with pytest.raises(ValueError, match="tanh_kernel must be one of torch, numpy"):
        _forward("cuda", policy, torch.randn(4, 11))
    with torch.no_grad(), pytest.raises(ValueError, match="tanh_kernel must be one of torch, numpy"):
        critic.values(torch.randn(4, 11), "cuda")


def _layer_by_layer(mlp: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """`mlp(x)` with numpy's tanh, written out."""
    for layer in mlp:
        if isinstance(layer, torch.nn.Linear):
            x = layer(x)
        else:
            x = torch.from_numpy(np.tanh(x.numpy()))
    return x


def test_the_batch_passes_take_the_kernel_and_torchs_is_the_modules_own() -> None:
    """The critic's values of a rollout and the batch's log-probs outside the update."""
    policy, critic, _ = learner(5)
    g = torch.Generator().manual_seed(3)
    obs, actions = 2 * torch.randn(6, 50, 11, generator=g), torch.randn(300, 3, generator=g)
    with torch.no_grad():
        assert torch.equal(critic.values(obs, "torch"), critic(obs))
        assert torch.equal(critic.values(obs, "numpy"), _layer_by_layer(critic.value_net, obs).squeeze(-1))
        assert not torch.equal(critic.values(obs, "numpy"), critic(obs))
        flat = obs.reshape(-1, 11)
        assert torch.equal(policy.log_prob(flat, actions, "torch"), policy.log_prob(flat, actions))
        mean = _layer_by_layer(policy.mean_net, flat)
        by_hand = torch.distributions.Normal(mean, policy.log_std.exp()).log_prob(actions).sum(-1)
        assert torch.equal(policy.log_prob(flat, actions, "numpy"), by_hand)
        assert torch.equal(forward_with(policy.mean_net, flat, "torch"), policy(flat))


@pytest.mark.parametrize("max_grad_norm", [None, 0.3])
def test_the_numpy_kernel_stays_close_to_autograd(
    max_grad_norm: float | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """As test_manual_update's multi-epoch test, the manual backend on numpy's tanh: the same
    tolerances against the reference, which computes torch's."""
    runs = []
    for manual in (False, True):
        policy, value, optimizer = learner(2)
        batch = batch_for(policy, 8 * 96 + 17, 11)
        for k in range(2):
            metrics = update(
                policy, value, optimizer, batch, manual=manual, monkeypatch=monkeypatch, seed=k,
                epochs=4, minibatch_size=96, entropy_coef=0.01, vf_coef=0.5, max_grad_norm=max_grad_norm,
                tanh_kernel="numpy",
            )  # fmt: skip
        runs.append((policy, value, optimizer, metrics))
    (ref_pol, ref_crit, ref_opt, ref_metrics), (pol, crit, opt, metrics) = runs
    for key in metrics:
        assert metrics[key] == pytest.approx(ref_metrics[key], rel=1e-4, abs=1e-6), key
    for p, q in zip(params_of(pol, crit), params_of(ref_pol, ref_crit), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
        assert_close_rel(opt.state[p]["exp_avg"], ref_opt.state[q]["exp_avg"], 1e-3)


def _settings(kernel: str) -> UpdateSettings:
    return UpdateSettings(0.2, 3, 128, 0.01, 0.5, tanh_kernel=kernel)


def test_the_critics_placement_changes_no_bit_on_the_numpy_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    """Interleaved on this thread, on a helper thread, in an env process: the same bits; and not the
    torch kernel's."""
    from workers.sampling import VecEnv

    monkeypatch.setenv("ORCH_ENV_THREADS", "1")
    horizon, n = 40, 16  # B = 640
    outcomes = []

    def run(kernel: str, how) -> tuple:
        policy, value, optimizer = learner(4)
        batch = batch_for(policy, horizon * n, 6)
        metrics = how(policy, value, optimizer, batch, kernel)
        return outcome(policy, value, optimizer, metrics)

    def interleaved(policy, value, optimizer, batch, kernel):
        return ppo.ppo_update(policy, value, optimizer, batch, _settings(kernel), generator=torch.Generator())

    def on_thread(policy, value, optimizer, batch, kernel):
        monkeypatch.setenv("ORCH_ENV_THREADS", "2")
        try:
            settings = _settings(kernel)
            return ppo.ppo_update(policy, value, optimizer, batch, settings, generator=torch.Generator())
        finally:
            monkeypatch.setenv("ORCH_ENV_THREADS", "1")

    with VecEnv("hopper", n, seed=0, processes=2, horizon=horizon) as vec:
        calls: list[str] = []
        job = update_parallel.critic_job

        def recording_job(*args):
            made = job(*args)
            calls.append(made.tanh_kernel)
            return made

        monkeypatch.setattr(update_parallel, "critic_job", recording_job)

        def in_env_process(policy, value, optimizer, batch, kernel):
            return ppo.ppo_update(
                policy, value, optimizer, batch, _settings(kernel), generator=torch.Generator(),
                executor=vec.executor,
            )  # fmt: skip

        outcomes = [run("numpy", how) for how in (interleaved, on_thread, in_env_process)]
        torch_kernel = run("torch", in_env_process)
    assert calls == ["numpy", "torch"]  # the env process was sent each kernel
    assert_bit_identical(outcomes[0], outcomes[1])
    assert_bit_identical(outcomes[0], outcomes[2])
    assert not all(torch.equal(a, b) for a, b in zip(outcomes[0][0], torch_kernel[0], strict=True))


TINY = TrainConfig(num_envs=2, horizon=32, batch_size=16, epochs=2, total_timesteps=64, snapshot_every=1)


@pytest.mark.parametrize("algorithm", ["ppo", "acc-rarl"])
def test_training_runs_its_update_on_the_chosen_kernel(
    algorithm: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The update's networks, the rollout's values and the batch's log-probs all on the key's kernel."""
    kernels: list[str] = []
    passes: list[str] = []
    made, forward = manual_update.TanhMLP.__init__, networks.forward_with

    def recording(self, *args, tanh_kernel: str = "torch", **kwargs) -> None:
        kernels.append(tanh_kernel)
        made(self, *args, tanh_kernel=tanh_kernel, **kwargs)

    def recording_forward(mlp, x, tanh_kernel):
        passes.append(tanh_kernel)
        return forward(mlp, x, tanh_kernel)

    monkeypatch.setattr(manual_update.TanhMLP, "__init__", recording)
    monkeypatch.setattr(networks, "forward_with", recording_forward)
    results = {}
    for kernel in ("torch", "numpy"):
        kernels.clear()
        passes.clear()
        config = dataclasses.replace(TINY, algorithm=algorithm, tanh_kernel=kernel, seed=3)
        with Trainer(config, f"file://{tmp_path / kernel}") as t:
            t.run_iterations(1)
            algo = t.algorithm
            policy = algo.policy if algorithm == "ppo" else algo.protagonist
            results[kernel] = torch.cat([p.detach().flatten() for p in policy.parameters()])
        assert kernels and set(kernels) == {kernel}
        if kernel == "numpy":  # V(s), V(s') of each critic and each learner's log-probs
            critics = 1 if algorithm == "ppo" else 2
            assert passes == ["numpy"] * (2 * critics + 1) * (1 if algorithm == "ppo" else 2)
    torch.testing.assert_close(results["numpy"], results["torch"], rtol=1e-4, atol=1e-5)
    assert not torch.equal(results["numpy"], results["torch"])


GRID = """\
name: kernels
source: hopper
train:
{extra}evaluate:
  targets: [hopper]
"""


def test_the_key_is_a_grid_axis_left_out_of_records_at_its_default() -> None:
    runs = parse_grid(GRID.format(extra="  tanh_kernel: [torch, numpy]\n"), "g.yaml").runs
    assert [run.train_config().tanh_kernel for run in runs] == ["torch", "numpy"]
    assert "tanh_kernel" not in recorded_config(runs[0].config)  # runs recorded before the key match
    assert recorded_config(runs[1].config)["tanh_kernel"] == "numpy"
    (plain,) = parse_grid(GRID.format(extra=""), "g.yaml").runs
    assert plain.key == runs[0].key != runs[1].key
    with pytest.raises(SpecError, match=r"train\.tanh_kernel"):
        parse_grid(GRID.format(extra="  tanh_kernel: fast\n"), "g.yaml")
