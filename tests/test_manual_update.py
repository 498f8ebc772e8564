"""The hand-written PPO update (`workers/algos/manual_update.py`) against the autograd reference.

`ppo_update` runs the backend it is asked for (`backend="manual"` refuses what the hand-written steps
do not support); these tests run both on the same networks and batches and compare parameters, Adam
moments and metrics.
"""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch
from torch import nn

from workers.algos import manual_update, ppo, update_parallel
from workers.algos.batch import UpdatePlan
from workers.algos.common import ADAM_BETAS, ADAM_EPS
from workers.algos.losses import policy_loss
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.update import UpdateSettings, resolve_backend
from workers.snapshot import load_optimizer_state, optimizer_state

OBS, ACT = 11, 3
LR = 1e-3
METRICS = ["policy_loss", "approx_kl", "clip_fraction", "value_loss", "entropy"]


def learner(seed: int, *, critic: bool = True, lr: float = LR):
    """Networks and an Adam as `PPO.__init__` builds them; log std moved off 0 so that its gradient
    is not special."""
    g = torch.Generator().manual_seed(seed)
    policy = GaussianPolicy(OBS, ACT, generator=g)
    value = Critic(OBS, generator=g) if critic else None
    with torch.no_grad():
        policy.log_std.copy_(0.3 * torch.randn(ACT, generator=g))
    params = [*policy.parameters(), *(value.parameters() if value is not None else ())]
    optimizer = torch.optim.Adam(params, lr=lr, betas=ADAM_BETAS, eps=ADAM_EPS, foreach=True)
    return policy, value, optimizer


def batch_for(policy: GaussianPolicy, n: int, seed: int, spread: float = 0.5) -> ppo.PPOBatch:
    """Actions drawn from `policy`; logp_old moved by N(0, spread) so that many ratios fall outside
    [1 - clip, 1 + clip] on both sides."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    with torch.no_grad():
        actions = policy.sample(obs, torch.randn(n, ACT, generator=g))
        logp = policy.log_prob(obs, actions)
    logp_old = logp + spread * torch.randn(n, generator=g)
    return ppo.PPOBatch(obs, actions, logp_old, torch.randn(n, generator=g), torch.randn(n, generator=g))


def update(policy, critic, optimizer, batch, *, manual: bool, monkeypatch, seed: int = 5, **kwargs):
    """`ppo_update` by the manual (hand-written) or the autograd backend."""
    args = {
        "clip": 0.2,
        "epochs": 1,
        "minibatch_size": batch.obs.shape[0],
        "entropy_coef": 0.0,
        "vf_coef": 1.0,
    }
    args |= kwargs
    backend = "manual" if manual else "autograd"
    assert resolve_backend(backend, policy, critic, optimizer, batch) == backend
    return ppo.ppo_update(
        policy,
        critic,
        optimizer,
        batch,
        UpdateSettings(**args),
        generator=torch.Generator().manual_seed(seed),
        backend=backend,
    )


def params_of(policy, critic) -> list[nn.Parameter]:
    return [*policy.parameters(), *(critic.parameters() if critic is not None else ())]


def assert_close_rel(actual: torch.Tensor, expected: torch.Tensor, rel: float) -> None:
    """Elementwise within `rel` of the tensor's largest magnitude (float32 sums of ~1000 terms)."""
    scale = float(expected.abs().max())
    torch.testing.assert_close(actual, expected, rtol=rel, atol=rel * scale)


def both_paths(seed: int, monkeypatch, *, critic: bool = True, n: int = 512, spread: float = 0.5, **kwargs):
    results = []
    for manual in (False, True):
        policy, value, optimizer = learner(seed, critic=critic)
        start = [p.detach().clone() for p in params_of(policy, value)]
        batch = batch_for(policy, n, seed + 100, spread)
        metrics = update(policy, value, optimizer, batch, manual=manual, monkeypatch=monkeypatch, **kwargs)
        results.append((policy, value, optimizer, start, metrics))
    return results


# --- one minibatch step: gradients, Adam, metrics ----------------------------------------------------


@pytest.mark.parametrize(
    "critic, clip, entropy_coef, vf_coef",
    [(True, 0.2, 0.0, 1.0), (True, 0.1, 0.01, 0.5), (True, 0.3, -0.02, 2.0), (False, 0.2, 0.01, 1.0)],
)
def test_one_step_equals_autograd(
    critic: bool, clip: float, entropy_coef: float, vf_coef: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    (ref_pol, ref_crit, ref_opt, start, ref_metrics), (pol, crit, opt, _, metrics) = both_paths(
        0, monkeypatch, critic=critic, clip=clip, entropy_coef=entropy_coef, vf_coef=vf_coef
    )
    # the batch exercises both sides of the clipping
    fresh = learner(0, critic=critic)[0]
    batch = batch_for(fresh, 512, 100)
    with torch.no_grad():
        ratio = (fresh.log_prob(batch.obs, batch.actions) - batch.logp_old).exp()
    assert (ratio > 1 + clip).float().mean() > 0.2 and (ratio < 1 - clip).float().mean() > 0.2

    assert list(metrics) == list(ref_metrics) == [k for k in METRICS if critic or k != "value_loss"]
    for key in metrics:
        assert metrics[key] == pytest.approx(ref_metrics[key], rel=2e-6, abs=1e-7), key
    for p, q, p0 in zip(params_of(pol, crit), params_of(ref_pol, ref_crit), start, strict=True):
        # Adam's first step is -lr g / (|g| + eps): where a gradient of order eps cancels over the
        # batch its last bits move the step by up to ~1e-4 lr
        torch.testing.assert_close(p, q, rtol=2.5e-7, atol=1e-4 * LR)
        assert not torch.equal(p, p0)
        s, r = opt.state[p], ref_opt.state[q]
        assert list(s) == list(r) == ["step", "exp_avg", "exp_avg_sq"]
        assert s["step"].dtype == r["step"].dtype and float(s["step"]) == float(r["step"]) == 1.0
        assert_close_rel(s["exp_avg"], r["exp_avg"], 2e-6)
        assert_close_rel(s["exp_avg_sq"], r["exp_avg_sq"], 4e-6)


def test_surrogate_weight_is_autograds_at_ties_and_bounds() -> None:
    """d min(r A, clamp(r) A) / dr against autograd, for ratios exactly on the clip bounds, one ulp
    either side, inside, outside, and advantages 0 or where r A and clamp(r) A round to a tie."""
    clip = 0.2
    lo, hi = torch.tensor(1 - clip), torch.tensor(1 + clip)
    ups, downs = torch.tensor(float("inf")), torch.tensor(0.0)
    ratios = [lo, hi, torch.nextafter(lo, downs), torch.nextafter(lo, ups), torch.nextafter(hi, downs)]
    ratios += [torch.nextafter(hi, ups), torch.tensor(1.0), torch.tensor(0.5), torch.tensor(1.7)]
    ratio_values = torch.stack(ratios)
    # advantages for which r A == clamp(r) A although r != clamp(r)
    just_out = torch.nextafter(hi, ups)
    candidates = torch.linspace(0.7, 0.99, 3001)
    rounding_ties = candidates[(just_out * candidates) == (hi * candidates)][:3]
    assert len(rounding_ties) == 3
    advantages = torch.cat([torch.tensor([1.0, -1.0, 0.0, 0.3, -2.5]), rounding_ties, -rounding_ties])
    ratio = ratio_values.repeat_interleave(len(advantages))
    adv = advantages.repeat(len(ratio_values))

    r = ratio.clone().requires_grad_(True)
    torch.minimum(r * adv, torch.clamp(r, 1 - clip, 1 + clip) * adv).sum().backward()

    surrogate, clamped = ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip)
    weight = manual_update.surrogate_weight(
        surrogate, clamped * adv, clamped, ratio, out=torch.empty_like(ratio), scratch=torch.empty_like(ratio)
    )
    assert torch.equal((1 + weight) / 2 * adv, r.grad)
    assert set(weight.tolist()) == {-1.0, 0.0, 1.0}  # all three cases occur


def test_policy_loss_gradient_matches_losses_module() -> None:
    """The d_logp the manual step uses, rebuilt from its pieces, is autograd's through
    `losses.policy_loss` (the reference's own loss function)."""
    g = torch.Generator().manual_seed(3)
    m, clip = 300, 0.2
    logp_old = torch.randn(m, generator=g)
    logp = (logp_old + 0.4 * torch.randn(m, generator=g)).requires_grad_(True)
    adv = torch.randn(m, generator=g)
    loss, _ = policy_loss(logp, logp_old, adv, clip)
    loss.backward()

    ratio = (logp.detach() - logp_old).exp()
    surrogate, clamped = ratio * adv, ratio.clamp(1 - clip, 1 + clip)
    weight = manual_update.surrogate_weight(
        surrogate, clamped * adv, clamped, ratio, out=torch.empty(m), scratch=torch.empty(m)
    )
    half_d = surrogate * (-0.5 / m)
    torch.testing.assert_close(half_d + half_d * weight, logp.grad, rtol=1e-6, atol=1e-9)


# --- whole updates -----------------------------------------------------------------------------------


@pytest.mark.parametrize("critic, max_grad_norm", [(True, None), (False, None), (True, 0.3), (False, 0.3)])
def test_multi_epoch_update_stays_close_to_autograd(
    critic: bool, max_grad_norm: float | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """4 epochs of 8 minibatches, with a trailing partial minibatch (dropped) and a second update
    starting from the moments the first left; clipped to a global norm that binds on most steps."""
    runs = []
    for manual in (False, True):
        policy, value, optimizer = learner(2, critic=critic)
        batch = batch_for(policy, 8 * 96 + 17, 11)
        for k in range(2):
            metrics = update(
                policy, value, optimizer, batch, manual=manual, monkeypatch=monkeypatch, seed=k,
                epochs=4, minibatch_size=96, entropy_coef=0.01, vf_coef=0.5, max_grad_norm=max_grad_norm,
            )  # fmt: skip
        runs.append((policy, value, optimizer, metrics))
    (ref_pol, ref_crit, ref_opt, ref_metrics), (pol, crit, opt, metrics) = runs
    assert list(metrics) == list(ref_metrics)
    for key in metrics:
        assert metrics[key] == pytest.approx(ref_metrics[key], rel=1e-4, abs=1e-6), key
    for p, q in zip(params_of(pol, crit), params_of(ref_pol, ref_crit), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
        assert float(opt.state[p]["step"]) == float(ref_opt.state[q]["step"]) == 64.0
        assert_close_rel(opt.state[p]["exp_avg"], ref_opt.state[q]["exp_avg"], 1e-3)


@pytest.mark.parametrize(
    "obs_dim, act_dim, policy_hidden, critic_hidden", [(17, 6, (32, 48, 16), (20,)), (5, 1, (8,), (64,) * 3)]
)
def test_other_shapes_stay_close_to_autograd(
    obs_dim: int, act_dim: int, policy_hidden: tuple, critic_hidden: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    runs = []
    for manual in (False, True):
        g = torch.Generator().manual_seed(12)
        policy = GaussianPolicy(obs_dim, act_dim, policy_hidden, generator=g)
        value = Critic(obs_dim, critic_hidden, generator=g)
        optimizer = torch.optim.Adam(params_of(policy, value), lr=LR, betas=ADAM_BETAS, eps=ADAM_EPS)
        n = 300
        obs = torch.randn(n, obs_dim, generator=g)
        with torch.no_grad():
            actions = policy.sample(obs, torch.randn(n, act_dim, generator=g))
            logp_old = policy.log_prob(obs, actions) + 0.3 * torch.randn(n, generator=g)
        batch = ppo.PPOBatch(obs, actions, logp_old, torch.randn(n, generator=g), torch.randn(n, generator=g))
        metrics = update(
            policy, value, optimizer, batch, manual=manual, monkeypatch=monkeypatch, epochs=2,
            minibatch_size=100, entropy_coef=0.01, vf_coef=0.5,
        )  # fmt: skip
        runs.append((params_of(policy, value), metrics))
    (ref_params, ref_metrics), (params, metrics) = runs
    assert metrics == pytest.approx(ref_metrics, rel=1e-5, abs=1e-7)
    for p, q in zip(params, ref_params, strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_manual_update_is_deterministic(monkeypatch: pytest.MonkeyPatch) -> None:
    outcomes = []
    for _ in range(2):
        policy, value, optimizer = learner(4)
        batch = batch_for(policy, 600, 9)
        metrics = update(
            policy,
            value,
            optimizer,
            batch,
            manual=True,
            monkeypatch=monkeypatch,
            epochs=3,
            minibatch_size=128,
        )
        outcomes.append((torch.cat([p.detach().flatten() for p in params_of(policy, value)]), metrics))
    assert torch.equal(outcomes[0][0], outcomes[1][0]) and outcomes[0][1] == outcomes[1][1]


def test_two_threads_are_bit_identical_to_one() -> None:
    """With 2 CPUs `ppo_update` runs the critic's steps on a helper thread (ORCH_ENV_THREADS=1: not):
    the same parameters, Adam state and metrics as one thread."""
    outcomes = []
    for epochs in (manual_update.manual_epochs, update_parallel.epochs_with_critic_on_thread):
        policy, value, optimizer = learner(8)
        batch = batch_for(policy, 700, 21)
        orders = [torch.randperm(700, generator=torch.Generator().manual_seed(k)) for k in range(3)]
        minibatches = [slice(s, s + 128) for s in range(0, 700 - 127, 128)]
        totals = epochs(
            policy, value, optimizer, UpdatePlan(batch, batch.advantages, orders, minibatches, 0.2, 0.01, 0.5)
        )
        outcomes.append(outcome(policy, value, optimizer, totals))
    assert_bit_identical(*outcomes)


def outcome(policy, value, optimizer, metrics) -> tuple:
    """Parameters, Adam moments (as a snapshot stores them: by parameter index) and metrics."""
    state = optimizer.state_dict()["state"]
    moments = [state[i][key] for i in sorted(state) for key in state[i]]
    return params_of(policy, value), moments, metrics


def assert_bit_identical(first: tuple, second: tuple) -> None:
    (params, state, metrics), (params_2, state_2, metrics_2) = first, second
    assert all(torch.equal(a, b) for a, b in zip(params, params_2, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(state, state_2, strict=True))
    assert metrics == metrics_2 and list(metrics) == list(metrics_2)


class SpyExecutor:
    """A VecEnv's executor, recording where each job ran."""

    def __init__(self, vec) -> None:
        self.executor = vec.executor
        self.buffers = self.executor.buffers
        self.pid = vec.env_pids[0]
        self.ran_in: list[int] = []

    def start(self, fn, *args):
        pending = self.executor.start(fn, *args)
        outer = self

        class Recorded:
            def result(self):
                value = pending.result()
                outer.ran_in.append(outer.pid)
                return value

        return Recorded()


@pytest.mark.parametrize("with_state", [False, True])
def test_the_critic_in_an_env_process_is_bit_identical(
    with_state: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The critic's steps in the VecEnv's env process, its batch through the shared learner buffers:
    the same parameters, Adam state and metrics as on this process's thread."""
    from workers.sampling import VecEnv

    monkeypatch.setenv("ORCH_ENV_THREADS", "1")
    horizon, n = 40, 16  # B = 640
    outcomes = []
    with VecEnv("hopper", n, seed=0, processes=2, horizon=horizon) as vec:
        for executor in (None, SpyExecutor(vec)):
            policy, value, optimizer = learner(4)
            batch = batch_for(policy, horizon * n, 6)
            calls = 2 if with_state else 1  # the second starts from moments the first left
            for k in range(calls):
                metrics = ppo.ppo_update(
                    policy, value, optimizer, batch, UpdateSettings(0.2, 3, 128, 0.01, 0.5),
                    generator=torch.Generator().manual_seed(k), executor=executor,
                )  # fmt: skip
            if executor is not None:
                assert executor.ran_in == [vec.env_pids[0]] * calls
            outcomes.append(outcome(policy, value, optimizer, metrics))
    assert_bit_identical(*outcomes)


def test_a_critic_failing_in_the_env_process_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    from workers.envgroups import EnvProcessError
    from workers.sampling import VecEnv

    def broken(*args: object) -> None:
        raise RuntimeError("critic step failed")

    monkeypatch.setattr(manual_update.CriticStep, "step", broken)  # the env process inherits it at the fork
    with VecEnv("hopper", 16, seed=0, processes=2, horizon=8) as vec:
        policy, value, optimizer = learner(9)
        batch = batch_for(policy, 128, 2)
        with pytest.raises(EnvProcessError, match="critic step failed"):
            ppo.ppo_update(
                policy, value, optimizer, batch, UpdateSettings(0.2, 1, 64, 0.0, 1.0), executor=vec.executor
            )
        vec.reset()  # the envs take commands again


def test_an_error_on_the_helper_thread_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object) -> None:
        raise RuntimeError("critic step failed")

    monkeypatch.setattr(manual_update.CriticStep, "step", broken)
    policy, value, optimizer = learner(9)
    before = [p.detach().clone() for p in params_of(policy, value)]
    batch = batch_for(policy, 256, 2)
    with pytest.raises(RuntimeError, match="critic step failed"):
        update_parallel.epochs_with_critic_on_thread(
            policy, value, optimizer,
            UpdatePlan(batch, batch.advantages, [torch.randperm(256)], [slice(0, 128)], 0.2, 0.0, 1.0),
        )  # fmt: skip
    # nothing written back: parameters and optimizer as they were
    assert all(torch.equal(p, b) for p, b in zip(params_of(policy, value), before, strict=True))
    assert not optimizer.state


# --- Adam state: torch's format, in the very same tensors --------------------------------------------


def test_adam_state_is_torchs_so_either_path_can_continue(monkeypatch: pytest.MonkeyPatch) -> None:
    """After a manual update the optimizer's state_dict (through a snapshot's flattening) loads into a
    fresh torch Adam, and continuing there by autograd gives what continuing by the manual backend gives."""
    policy, value, optimizer = learner(5)
    batch = batch_for(policy, 512, 13)
    kwargs = {"epochs": 2, "minibatch_size": 128, "entropy_coef": 0.01}
    update(policy, value, optimizer, batch, manual=True, monkeypatch=monkeypatch, **kwargs)

    tensors, metadata = optimizer_state(optimizer)
    twin_policy, twin_value, twin_optimizer = learner(99)  # other weights and a fresh Adam
    twin_policy.load_state_dict(policy.state_dict())
    twin_value.load_state_dict(value.state_dict())
    load_optimizer_state(twin_optimizer, tensors, metadata)
    assert twin_optimizer.state_dict()["param_groups"] == optimizer.state_dict()["param_groups"]

    update(policy, value, optimizer, batch, manual=True, monkeypatch=monkeypatch, seed=8, **kwargs)
    update(
        twin_policy,
        twin_value,
        twin_optimizer,
        batch,
        manual=False,
        monkeypatch=monkeypatch,
        seed=8,
        **kwargs,
    )
    for p, q in zip(params_of(policy, value), params_of(twin_policy, twin_value), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
        s, r = optimizer.state[p], twin_optimizer.state[q]
        assert float(s["step"]) == float(r["step"]) == 16.0
        assert_close_rel(s["exp_avg"], r["exp_avg"], 1e-4)
        assert_close_rel(s["exp_avg_sq"], r["exp_avg_sq"], 1e-4)


def test_a_run_may_switch_paths_at_any_update(monkeypatch: pytest.MonkeyPatch) -> None:
    """manual, autograd, manual on the same networks and optimizer stays close to autograd three times."""
    runs = []
    for paths in ((True, False, True), (False, False, False)):
        policy, value, optimizer = learner(10)
        batch = batch_for(policy, 384, 4)
        for k, manual in enumerate(paths):
            update(
                policy,
                value,
                optimizer,
                batch,
                manual=manual,
                monkeypatch=monkeypatch,
                seed=k,
                epochs=2,
                minibatch_size=96,
            )
        runs.append((params_of(policy, value), optimizer))
    (params, optimizer), (ref_params, ref_optimizer) = runs
    for p, q in zip(params, ref_params, strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
        assert float(optimizer.state[p]["step"]) == float(ref_optimizer.state[q]["step"]) == 24.0
        assert not any(t.is_inference() for t in optimizer.state[p].values())


def test_manual_state_has_torchs_layout_and_keeps_the_tensors(monkeypatch: pytest.MonkeyPatch) -> None:
    """A first manual update creates the state as torch's Adam would (keys, dtypes, shapes, layout); a
    later one updates those very tensors, and the parameters stay the same objects."""
    states = []
    for manual in (True, False):
        policy, value, optimizer = learner(6)
        batch = batch_for(policy, 256, 3)
        update(policy, value, optimizer, batch, manual=manual, monkeypatch=monkeypatch)
        states.append(optimizer.state_dict())
    (ours, theirs) = states
    assert ours["param_groups"] == theirs["param_groups"] and ours["state"].keys() == theirs["state"].keys()
    for i, state in ours["state"].items():
        assert list(state) == list(theirs["state"][i])
        for key, value in state.items():
            other = theirs["state"][i][key]
            assert (value.dtype, value.shape, value.stride()) == (other.dtype, other.shape, other.stride())

    policy, value, optimizer = learner(6)
    params = params_of(policy, value)
    batch = batch_for(policy, 256, 3)
    update(policy, value, optimizer, batch, manual=True, monkeypatch=monkeypatch)
    tensors = {id(t) for p in params for t in optimizer.state[p].values()}
    before = [p.detach().clone() for p in params]
    update(policy, value, optimizer, batch, manual=True, monkeypatch=monkeypatch, seed=6)
    assert params_of(policy, value) == params
    assert {id(t) for p in params for t in optimizer.state[p].values()} == tensors
    assert all(not torch.equal(p, b) for p, b in zip(params, before, strict=True))


# --- when the manual backend applies -------------------------------------------------------------------


def test_fallbacks_to_autograd(monkeypatch: pytest.MonkeyPatch) -> None:
    policy, value, _ = learner(7)
    batch = batch_for(policy, 128, 1)
    params = params_of(policy, value)

    def runs_manual(optimizer, *, critic=value, pol=policy) -> bool:
        """Whether `auto` takes the manual backend; where it does not, `manual` refuses."""
        chosen = resolve_backend("auto", pol, critic, optimizer, batch)
        if chosen == "autograd":
            with pytest.raises(ValueError, match="manual update does not support"):
                resolve_backend("manual", pol, critic, optimizer, batch)
        return chosen == "manual"

    adam = torch.optim.Adam(params, lr=1e-4, eps=1e-5)
    assert runs_manual(adam)
    assert not runs_manual(torch.optim.SGD(params, lr=1e-3))
    assert not runs_manual(torch.optim.AdamW(params, lr=1e-4))
    assert not runs_manual(torch.optim.Adam(params, lr=1e-4, weight_decay=1e-3))
    assert not runs_manual(torch.optim.Adam(params, lr=1e-4, amsgrad=True))
    assert not runs_manual(torch.optim.Adam(params, lr=torch.tensor(1e-4)))
    assert not runs_manual(torch.optim.Adam([{"params": params[:3]}, {"params": params[3:]}], lr=1e-4))
    extra = nn.Parameter(torch.zeros(2))
    assert not runs_manual(torch.optim.Adam([*params, extra], lr=1e-4))
    assert not runs_manual(torch.optim.Adam(params[:-1], lr=1e-4))
    # the policy's parameters alone: manual without a critic (SC-RARL's adversary), not with one
    policy_adam = torch.optim.Adam(list(policy.parameters()), lr=1e-4)
    assert runs_manual(policy_adam, critic=None)
    assert not runs_manual(policy_adam)
    assert not runs_manual(adam, critic=None)
    # networks other than the standard tanh MLPs
    relu = copy.deepcopy(policy)
    relu.mean_net[1] = nn.ReLU()
    assert not runs_manual(torch.optim.Adam([*relu.parameters(), *value.parameters()]), pol=relu)
    linear = GaussianPolicy(OBS, ACT, hidden=())
    assert not runs_manual(torch.optim.Adam([*linear.parameters(), *value.parameters()]), pol=linear)
    # state not left by torch's Adam over all of them together
    partial = torch.optim.Adam(params, lr=1e-4)
    partial.state[params[0]] = {
        "step": torch.tensor(3.0),
        "exp_avg": torch.zeros(3),
        "exp_avg_sq": torch.zeros(3),
    }
    assert not runs_manual(partial)
    # a float64 batch
    with monkeypatch.context():
        double = batch._replace(obs=batch.obs.double())
        assert not manual_update.supports(policy, value, adam, double)


def test_ppo_and_rarl_updates_take_the_manual_backend() -> None:
    """The optimizers PPO and every RARL structure build are ones the manual backend covers: it runs
    (it refuses what it does not support), and `auto` chooses it."""
    from workers.algos.rarl import RARL
    from workers.config import TrainConfig

    config = TrainConfig(num_envs=2, horizon=32, batch_size=16, total_timesteps=64, snapshot_every=10)
    algo = ppo.PPO(config, backend="manual")
    try:
        algo.iterate()
        assert (
            resolve_backend("auto", algo.policy, algo.critic, algo.optimizer, batch_for_dims(11, 3))
            == "manual"
        )
    finally:
        algo.close()
    for structure in ("rarl", "sc-rarl", "acc-rarl"):
        algo = RARL(dataclasses.replace(config, algorithm=structure), backend="manual")
        try:
            algo.iterate()
        finally:
            algo.close()


def test_an_unknown_backend_is_refused() -> None:
    policy, value, optimizer = learner(1)
    batch = batch_for(policy, 64, 1)
    with pytest.raises(ValueError, match="backend must be one of auto, autograd, manual"):
        ppo.ppo_update(policy, value, optimizer, batch, UpdateSettings(0.2, 1, 64, 0.0, 1.0), backend="fused")


def batch_for_dims(obs_dim: int, act_dim: int) -> ppo.PPOBatch:
    n = 8
    return ppo.PPOBatch(torch.zeros(n, obs_dim), torch.zeros(n, act_dim), *(torch.zeros(n) for _ in range(3)))
