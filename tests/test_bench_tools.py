"""The bench scripts' own arithmetic: the learning comparison, the code-agreement measure, and the
limit's raw stepping for each env the training bench measures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench import agreement, eval_forward, learning, learning_compare
from bench.rollout_stepper import Group
from bench.train_throughput import LimitWorkers


def _results(path: Path, impl: str, lasts: list[float], config: str = "thesis") -> str:
    runs = [
        {
            "run": {"impl": impl, "config": config, "seed": seed},
            "last_return": last,
            "best_return": last + 10.0,
            "train_s": 1.0,
        }
        for seed, last in enumerate(lasts)
    ]
    other = {"run": {"impl": impl, "config": "ppo1", "seed": 0}, "last_return": 1e6, "best_return": 1e6}
    path.write_text(json.dumps({"runs": [*runs, other]}))
    return str(path)


def test_learning_compare_reports_iqm_intervals_and_an_exact_permutation_test(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _results(tmp_path / "a.json", "orch", [1.0, 2.0])
    b = _results(tmp_path / "b.json", "orch", [3.0, 4.0])
    out = tmp_path / "cmp.json"
    assert learning_compare.main([f"new={a}", f"old={b}", "--json", str(out), "--bootstrap-reps", "200"]) == 0
    assert "all 6" in capsys.readouterr().out
    summary = json.loads(out.read_text())
    new = summary["codes"]["new"]["last_return"]
    assert new["values"] == [1.0, 2.0] and new["mean"] == pytest.approx(1.5)  # the ppo1 run is left out
    assert new["iqm_low"] <= new["iqm"] <= new["iqm_high"]
    (mean_test,) = [t for t in summary["tests"] if t["measure"] == "last_return" and t["statistic"] == "mean"]
    # 6 relabellings of 1, 2, 3, 4 into two pairs; |difference| >= 2 for two of them
    assert mean_test["difference"] == pytest.approx(-2.0)
    assert mean_test["pvalue"] == pytest.approx(1 / 3) and mean_test["exact"]


def test_learning_compare_merges_the_seeds_of_several_files(tmp_path: Path) -> None:
    first = _results(tmp_path / "a.json", "orch", [1.0, 2.0])
    again = _results(tmp_path / "b.json", "orch", [7.0, 8.0])
    name, runs = learning_compare.load(f"orch={first}", "thesis")
    assert name == "orch" and sorted(runs) == [0, 1]
    with pytest.raises(SystemExit, match="seed 0 twice"):
        learning_compare.load(f"orch={first},{again}", "thesis")
    later = json.loads(Path(again).read_text())
    for r in later["runs"]:
        r["run"]["seed"] += 2
    Path(again).write_text(json.dumps(later))
    _, runs = learning_compare.load(f"orch={first},{again}", "thesis")
    assert [runs[s]["last_return"] for s in sorted(runs)] == [1.0, 2.0, 7.0, 8.0]


def test_learning_compare_takes_one_implementation_of_a_file_holding_two(tmp_path: Path) -> None:
    orch = json.loads(Path(_results(tmp_path / "a.json", "orch", [1.0, 2.0])).read_text())["runs"]
    sb3 = json.loads(Path(_results(tmp_path / "b.json", "sb3", [5.0, 6.0])).read_text())["runs"]
    both = tmp_path / "both.json"
    both.write_text(json.dumps({"runs": orch + sb3}))
    with pytest.raises(SystemExit, match="holds runs of orch and sb3"):
        learning_compare.load(f"orch={both}", "thesis")
    _, runs = learning_compare.load(f"theirs={both}:sb3", "thesis")
    assert [runs[s]["last_return"] for s in sorted(runs)] == [5.0, 6.0]
    with pytest.raises(SystemExit, match="no run of config 'thesis' by ppo2"):
        learning_compare.load(f"x={both}:ppo2", "thesis")


def test_learning_compare_refuses_a_file_without_the_config(tmp_path: Path) -> None:
    a = _results(tmp_path / "a.json", "orch", [1.0, 2.0], config="ppo1")
    with pytest.raises(SystemExit, match="no run of config 'thesis'"):
        learning_compare.main([f"new={a}"])
    with pytest.raises(SystemExit, match="NAME=FILE"):
        learning_compare.main([a])


def test_agreement_is_relative_to_each_group_s_largest_magnitude(tmp_path: Path) -> None:
    ours = {"1/policy.w": np.array([2.0, -4.0]), "1/critic.w": np.array([1.0]), "1/obs_rms.mean": np.zeros(2)}
    theirs = {
        "1/policy.w": np.array([2.0, -4.2]),
        "1/critic.w": np.array([1.0]),
        "1/obs_rms.mean": np.ones(2),
    }
    np.savez(tmp_path / "ours.npz", **ours)
    np.savez(tmp_path / "theirs.npz", **theirs)
    d = agreement.differences(np.load(tmp_path / "ours.npz"), np.load(tmp_path / "theirs.npz"), 1)
    assert d["policy"] == pytest.approx(0.2 / 4.0)
    assert d["critic"] == 0.0
    assert d["normaliser"] == pytest.approx(1.0)  # all zeros here: the absolute difference
    assert np.isnan(d["adam"])  # neither code stored it under that name


def test_the_limit_processes_share_the_envs_in_consecutive_near_equal_runs() -> None:
    from bench.burst_workers import env_shares

    assert env_shares(16, 2) == [range(0, 8), range(8, 16)]
    assert env_shares(5, 3) == [range(0, 2), range(2, 4), range(4, 5)]  # the first ones larger


@pytest.mark.parametrize("env", ["hopper", "humanoid"])
def test_the_limit_steps_every_env_it_is_asked_to(env: str) -> None:
    with LimitWorkers(env, num_envs=3, processes=2) as limit:
        burst = limit.burst(5)
    assert burst["steps"] == 15
    assert burst["wall_s"] > 0 and burst["cpu_s"] > 0


@pytest.mark.parametrize("env", ["hopper", "humanoid"])
def test_the_training_bench_trains_the_env_it_measures(env: str) -> None:
    from bench.train_throughput import THESIS, bench_config

    config = bench_config(env, 3, horizon=64)
    assert config.source == env and config.horizon == 64
    assert config.total_timesteps == 3 * THESIS["num_envs"] * 64


@pytest.mark.parametrize("env", ["hopper", "humanoid"])
def test_the_replayed_limit_steps_the_very_physics_of_the_jobs_rollouts(env: str) -> None:
    import torch

    from bench.rollout_replay import ReplayWorkers
    from workers.algos.networks import GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd
    from workers.algos.rollout import actor_params
    from workers.sampling import Rollout, VecEnv

    horizon, n, seed = 40, 5, 3
    with VecEnv(env, n, seed=seed, processes=2, horizon=horizon) as vec:
        policy = GaussianPolicy(vec.obs_dim, vec.act_dim, generator=torch.Generator().manual_seed(0))
        actors = [actor_params(policy, RunningMeanStd(vec.obs_dim))]
        g = torch.Generator().manual_seed(1)
        vec.reset()
        rollouts = [
            [t.clone() for t in vec.collect(actors, 3 * torch.randn(horizon, n, vec.act_dim, generator=g))]
            for _ in range(3)
        ]
    first, second, third = (Rollout(*r) for r in rollouts)
    assert int(first.dones.sum() + second.dones.sum()) > 0  # episodes ended: resets are replayed
    with ReplayWorkers(env, n, processes=2, seed=seed) as replay:
        assert replay.replay(first)["exact"] and replay.replay(second)["exact"]
        burst = replay.replay(third._replace(actions=third.actions * 0.5))  # not the physics stepped
        assert burst["steps"] == horizon * n and not burst["exact"]
        assert replay.total()["bursts"] == 3 and not replay.total()["exact"]
        replay.restart()  # a new job from the same seeds: its first rollout is the first again
        assert replay.replay(first)["exact"]


def test_both_steppers_start_from_the_same_state_and_step_every_env() -> None:
    group = Group("hopper", envs=2, steps=3, seed=0)
    loop, loop_s = group.per_env_loop()
    batched, batched_s = group.batched()
    assert loop.shape == batched.shape == (3, 2, group.nstate)
    # the first env step starts from the same state in both (the warm start only differs after it)
    np.testing.assert_array_equal(loop[0], batched[0])
    assert not np.array_equal(loop[0], loop[2])  # the physics moved
    assert loop_s > 0 and batched_s > 0


def test_the_memory_step_trains_one_iteration_of_the_env(capsys: pytest.CaptureFixture[str]) -> None:
    from bench.train_throughput import _memory_child

    _memory_child("hopper", 8)
    shown = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert shown["env"] == "hopper" and shown["peak_rss_mib"] > 0 and shown["iteration_s"] > 0


def test_the_training_bench_trains_on_the_tanh_kernel_it_is_given(monkeypatch: pytest.MonkeyPatch) -> None:
    from bench import train_throughput

    trained: list[str] = []

    def memory_child(env_name: str, horizon: int) -> None:
        trained.append(train_throughput.bench_config(env_name, 1, horizon=horizon).tanh_kernel)

    monkeypatch.setattr(train_throughput, "_memory_child", memory_child)
    monkeypatch.setitem(train_throughput.THESIS, "tanh_kernel", "torch")
    for kernel in ("numpy", "torch"):
        argv = ["--memory-child", "hopper", "--horizon", "8", "--tanh-kernel", kernel]
        assert train_throughput.main(argv) == 0
    assert trained == ["numpy", "torch"]


def test_the_orthogonal_variant_starts_the_networks_as_sb3_does() -> None:
    import torch

    from workers.algos.networks import Critic, GaussianPolicy

    policy, critic = GaussianPolicy(11, 3), Critic(11)
    learning.orthogonal_init(policy, critic, seed=0)
    (h1, h2, out), (v1, v2, vout) = (
        [m for m in net if isinstance(m, torch.nn.Linear)] for net in (policy.mean_net, critic.value_net)
    )
    # orthogonal rows (out <= in) or columns (out > in), scaled by the gain
    assert torch.allclose(h1.weight.T @ h1.weight, 2 * torch.eye(11), atol=1e-5)  # 64 x 11
    assert torch.allclose(h2.weight @ h2.weight.T, 2 * torch.eye(64), atol=1e-5)
    assert torch.allclose(out.weight @ out.weight.T, 1e-4 * torch.eye(3), atol=1e-8)
    assert torch.allclose(vout.weight @ vout.weight.T, torch.eye(1), atol=1e-5)
    assert all(float(m.bias.detach().abs().max()) == 0.0 for m in (h1, h2, out, v1, v2, vout))
    again_policy, again_critic = GaussianPolicy(11, 3), Critic(11)
    learning.orthogonal_init(again_policy, again_critic, seed=0)
    assert torch.equal(again_policy.mean_net[0].weight, h1.weight)  # seeded


def test_a_learning_run_trains_and_evaluates_with_the_variant(monkeypatch: pytest.MonkeyPatch) -> None:
    started: list[int] = []
    init = learning.orthogonal_init
    monkeypatch.setattr(
        learning, "orthogonal_init", lambda p, c, seed: (started.append(seed), init(p, c, seed))
    )
    spec = learning.RunSpec("orch", "thesis", 3, 4 * 2048, 2 * 2048, 1, 50, variant="orthogonal-init")
    result = learning.run_orch(spec)
    assert started == [3]
    assert result["label"] == "orch+orthogonal-init/thesis/seed3"
    assert result["run"]["source"] == "hopper" and result["run"]["variant"] == "orthogonal-init"
    assert [p["timesteps"] for p in result["curve"]] == [4096, 8192]
    assert all(np.isfinite(p["eval_return"]) for p in result["curve"])
    for p in result["curve"]:  # the snapshot's own update and the largest of the two since the last one
        assert np.isfinite(p["entropy"]) and 0 <= p["clip_fraction"] <= 1
        assert p["approx_kl_max"] >= p["approx_kl"] > 0
    assert any(p["approx_kl_max"] > p["approx_kl"] for p in result["curve"])


def test_agreement_trains_the_setting_it_is_given(tmp_path: Path) -> None:
    assert learning.source_of("humanoid") == "humanoid" and learning.source_of("thesis") == "hopper"
    assert "source" not in learning.train_params("humanoid")
    agreement.train(agreement.ROOT, tmp_path / "run", 1, "thesis")
    saved = np.load(tmp_path / "run.npz")
    assert saved["1/obs_rms.mean"].shape == (11,)  # Hopper's observation
    assert len(json.loads((tmp_path / "run.json").read_text())) == 1


def test_per_minibatch_advantages_standardise_before_the_loss() -> None:
    import torch

    seen: list[torch.Tensor] = []
    loss = learning.per_minibatch_advantages(lambda new, old, adv, clip: seen.append(adv) or (adv.sum(), {}))
    advantages = torch.tensor([1.0, 2.0, 3.0, 6.0])
    loss(torch.zeros(4), torch.zeros(4), advantages, 0.2)
    expected = (advantages - 3.0) / (torch.tensor([4.0, 1.0, 0.0, 9.0]).sum() / 3).sqrt()
    assert torch.allclose(seen[0], expected, atol=1e-6)


def test_the_sb3_variant_trains_through_the_per_minibatch_loss_and_restores_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from workers.algos import update

    original = update.policy_loss
    calls: list[int] = []

    def counting(policy_loss: object) -> object:
        def loss(*args: object) -> object:
            calls.append(1)
            return policy_loss(*args)  # type: ignore[operator]

        return loss

    monkeypatch.setattr(learning, "per_minibatch_advantages", counting)
    spec = learning.RunSpec("orch", "thesis", 0, 2048, 2048, 1, 50, variant="sb3-init-and-advantages")
    result = learning.run_orch(spec)
    assert calls and len(calls) == 10 * 4  # 10 epochs x 4 minibatches of 512, through autograd's loss
    assert update.policy_loss is original
    assert result["label"] == "orch+sb3-init-and-advantages/thesis/seed0"


@pytest.mark.parametrize(
    "variant, expected_count", [("normc-init", 2048 + 1e-4), ("collection-normalizer", 1e-4)]
)
def test_the_collection_normalizer_variant_batches_with_the_statistics_the_rollout_used(
    monkeypatch: pytest.MonkeyPatch, variant: str, expected_count: float
) -> None:
    from workers.algos import ppo

    original = ppo.make_ppo_batch
    counts: list[float] = []

    def spying(
        rollout: object, advantages: object, returns: object, policy: object, obs_rms: object, *rest: str
    ) -> object:
        counts.append(obs_rms.count)  # type: ignore[attr-defined]
        return original(rollout, advantages, returns, policy, obs_rms, *rest)  # type: ignore[arg-type]

    monkeypatch.setattr(ppo, "make_ppo_batch", spying)
    spec = learning.RunSpec("orch", "thesis", 0, 2048, 2048, 1, 50, variant=variant)
    learning.run_orch(spec)
    # one iteration of 2048 steps: its rollout was collected with the initial statistics
    assert counts == [pytest.approx(expected_count)]


def test_the_std_floor_variant_divides_by_ppo1s_floored_std_and_restores_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import numpy as np

    from workers.algos import ppo
    from workers.algos.normalizer import RunningMeanStd

    original = ppo.make_ppo_batch
    scales: list[np.ndarray] = []

    def spying(
        rollout: object,
        advantages: object,
        returns: object,
        policy: object,
        obs_rms: RunningMeanStd,
        *rest: str,
    ) -> object:
        scales.append(obs_rms.scale)
        np.testing.assert_array_equal(obs_rms.scale, np.sqrt(np.maximum(obs_rms.var, 1e-2)))
        return original(rollout, advantages, returns, policy, obs_rms, *rest)  # type: ignore[arg-type]

    monkeypatch.setattr(ppo, "make_ppo_batch", spying)
    learning.run_orch(learning.RunSpec("orch", "thesis", 0, 2048, 2048, 1, 50, variant="std-floor"))
    assert len(scales) == 1 and scales[0].min() == pytest.approx(0.1), "a component below the floor"
    rms = RunningMeanStd(2)
    rms.var = np.array([1e-6, 4.0])
    np.testing.assert_array_equal(rms.scale, np.sqrt(rms.var + 1e-8))


def test_the_forward_forms_are_batch_invariant_and_agree_with_the_evaluation_job(tmp_path: Path) -> None:
    out = tmp_path / "forward.json"
    assert (
        eval_forward.main(
            ["--snapshots", "3", "--seeds", "4", "--steps", "2", "--repeats", "1", "--json", str(out)]
        )
        == 0
    )
    summary = json.loads(out.read_text())["summary"]
    assert summary["exact"] == {"current": True, "outer": True, "per-snapshot": True}
    assert summary["largest_difference"]["current"] == 0.0
    assert summary["largest_difference"]["per-snapshot"] == 0.0  # the same sums, a snapshot at a time
    assert 0.0 <= summary["largest_difference"]["outer"] < 1e-5
    assert summary["mj_step_us"] > 0


def test_a_batch_dependent_forward_is_caught() -> None:
    import torch

    stacked = eval_forward.stacked_policies(2, seed=0)
    x = stacked.normalize(np.random.default_rng(1).normal(size=(2, 3, 11)))

    def shifted_by_batch(st: object) -> object:
        # a stream's result depends on how many streams the batch holds
        return lambda obs: st.mean_actions(obs) + 1e-3 * obs.shape[1]  # type: ignore[attr-defined]

    assert not eval_forward.batch_invariant(shifted_by_batch, stacked, x)
    assert eval_forward.batch_invariant(lambda st: st.mean_actions, stacked, x)  # type: ignore[attr-defined]
    assert isinstance(x, torch.Tensor)


def test_cpu_by_phase_accounts_for_the_iteration(tmp_path: Path) -> None:
    from bench import cpu_by_phase

    out = tmp_path / "cpu.json"
    assert cpu_by_phase.main(["--iterations", "2", "--horizon", "64", "--json", str(out)]) == 0
    summary = json.loads(out.read_text())["summary"]
    phases = summary["phases"]
    assert {"iteration", "collect_rollout", "ppo_update", "other"} <= set(phases)
    parts = ("collect_rollout", *cpu_by_phase.OUTSIDE_ROLLOUT, "other")
    assert sum(phases[p]["wall_s"] for p in parts) == pytest.approx(phases["iteration"]["wall_s"])
    assert phases["rollout_values"]["wall_s"] <= phases["collect_rollout"]["wall_s"]
    for name, p in phases.items():
        if name != "other":
            assert p["wall_s"] > 0 and 0 <= p["busy_cores"] <= summary["cores"] + 0.5, (name, p)
    it = phases["iteration"]
    assert summary["shortest_iteration_s"] == pytest.approx(it["cpu_s"] / summary["cores"])
    assert summary["overlap_bound"] == pytest.approx(it["wall_s"] / summary["shortest_iteration_s"])
    import workers.algos.ppo as ppo

    assert ppo.collect_rollout.__name__ == "collect_rollout", "the timing wrappers are removed"


@pytest.mark.parametrize("env", ["hopper", "humanoid"])
def test_env_logic_times_the_observe_step_against_the_physics(tmp_path: Path, env: str) -> None:
    from bench import env_logic

    out = tmp_path / "logic.json"
    assert (
        env_logic.main(["--env", env, "--envs", "2", "--steps", "20", "--repeats", "1", "--json", str(out)])
        == 0
    )
    summary = json.loads(out.read_text())["summary"]
    assert summary["env"] == env and summary["observe_step_us"] > 0 and summary["physics_us"] > 0
    assert summary["share_of_step"] == pytest.approx(
        summary["observe_step_us"] / (summary["observe_step_us"] + summary["physics_us"])
    )


def test_learning_compare_compares_settings_one_per_file(tmp_path: Path) -> None:
    def setting(path: Path, name: str, lasts: list[float]) -> str:
        runs = [
            {"run": {"impl": "orch", "config": "thesis16", "setting": name, "seed": s}, "last_return": x,
             "best_return": x, "train_s": 1.0}
            for s, x in enumerate(lasts)
        ]  # fmt: skip
        path.write_text(json.dumps({"runs": runs}))
        return str(path)

    a = setting(tmp_path / "a.json", "thesis16 batch_size=32", [1.0, 2.0])
    b = setting(tmp_path / "b.json", "thesis16", [3.0, 4.0])
    _, runs = learning_compare.load(f"a={a}", learning_compare.ANY)
    assert sorted(runs) == [0, 1]
    both = tmp_path / "both.json"
    both.write_text(
        json.dumps(
            {"runs": json.loads(Path(a).read_text())["runs"] + json.loads(Path(b).read_text())["runs"]}
        )
    )
    with pytest.raises(SystemExit, match="several settings"):
        learning_compare.load(f"x={both}", learning_compare.ANY)
    _, named = learning_compare.load(f"x={both}", "thesis16")  # or name the one wanted
    assert [r["last_return"] for r in named.values()] == [3.0, 4.0]


def test_readings_table_reads_each_seed_at_the_points_asked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bench import readings_table

    def point(it: int, ret: float, heavy: float) -> dict[str, object]:
        return {"iteration": it, "timesteps": it * 100, "eval_return": ret, "explained_variance": 0.5,
                "targets": {"hopper?torso_mass=6": heavy}}  # fmt: skip

    curve = [point(1, 100.0, 50.0), point(2, 3100.0, 900.0), point(3, 2000.0, 950.0)]
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"runs": [{"run": {"seed": 0}, "curve": curve}]}))
    assert (
        readings_table.main(
            [f"s={path}", "--at", "200", "--targets", "hopper?torso_mass=6", "--by-iteration", "2"]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "900 (it 2)" in out  # the best at or before iteration 2, not the later 950
    assert "200" in out and "0.50" in out  # source reached 3,000 at 200 steps; the early EV


def test_recipe_costs_prices_each_recipe_and_sizes_the_full_ones_on_a_cluster(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from bench import recipe_costs

    configs = Path(__file__).resolve().parents[1] / "configs"
    recipes = [configs / "thesis-hopper-source.yaml", configs / "thesis-hopper-source-mini.yaml"]
    out = tmp_path / "costs.json"
    argv = ["recipe_costs.py", "--configs", *map(str, recipes), "--nodes", "1", "100", "--cores", "1"]
    monkeypatch.setattr("sys.argv", [*argv, "--json", str(out)])
    recipe_costs.main()  # the calibration's stand-ins (tests/conftest.py) price it
    doc = json.loads(out.read_text())
    full, mini = doc["recipes"]
    assert (full["name"], mini["name"]) == ("thesis-hopper-source", "thesis-hopper-source-mini")
    assert full["train_core_h"] > mini["train_core_h"] > 0 and full["results"] > mini["results"]
    small, large = doc["clusters"]  # the full recipe alone: the mini is not in the cluster's grid
    assert (small["cores"], large["cores"]) == (1, 100)
    assert small["bound"] == "work" and small["work_s"] == pytest.approx(100 * large["work_s"])
    assert small["wall_s"] > large["wall_s"] > 0
    assert large["bound"] == "longest run" and large["longest_run_recipe"] == "thesis-hopper-source"
    assert large["longest_run_s"] == pytest.approx(full["longest_run_s"] + full["last_eval_s"])
    assert large["wall_s"] == pytest.approx(doc["startup_s"] + large["longest_run_s"])
    assert "one scheduler's cores" in capsys.readouterr().out


def test_the_scaling_bench_says_where_the_idle_time_went() -> None:
    from bench.scaling import where_time_went

    def span(pid: int, start: float, dur: float) -> dict[str, object]:
        return {"pid": pid, "ts": start * 1e6, "dur": dur * 1e6, "cat": "task::evaluate"}

    # jobs at 12-13, 13.5-15, 14-14.5 and 16-17: none 0.5 + 1 s, one 1 + 1 + 1 s, two 0.5 s
    spans = [span(1, 12, 1), span(1, 13.5, 1.5), span(2, 14, 0.5), span(2, 16, 1)]
    assert where_time_went(spans, start_s=10.0, end_s=18.0) == {
        "before_first_job_s": 2.0,
        "after_last_job_s": 1.0,
        "running_s": [1.5, 3.0, 0.5],
    }
    assert where_time_went([], 10.0, 18.0)["before_first_job_s"] == 8.0


def test_the_scaling_bench_tells_actors_on_one_node_apart_and_cuts_their_calls_into_runs() -> None:
    from bench.scaling import is_evaluation, run_chains, runs_per_actor

    def call(worker: str, name: str, start: float, dur: float) -> dict[str, object]:
        cat = "task::evaluate" if name == "" else f"task::TrainerHost.{name}"
        return {"pid": "192.0.2.2", "tid": worker, "ts": start * 1e6, "dur": dur * 1e6, "cat": cat}

    # two actors on one node (Ray's `pid` is the node): a trains two runs and then evaluates (lent);
    # b trains one; one evaluation task
    spans = [
        call("a", "__init__", 0, 1),
        call("a", "run_iterations", 1, 2),
        call("a", "begin", 3, 0.5),
        call("a", "run_iterations", 3.5, 1),
        call("a", "evaluate", 4.5, 2),
        call("b", "__init__", 0, 1),
        call("b", "run_iterations", 1, 1),
        call("c", "", 2, 1),
    ]
    assert [is_evaluation(ev) for ev in spans].count(True) == 2
    assert runs_per_actor(spans) == [2, 1]
    assert sorted(run_chains(spans)) == [1.5, 2.0, 3.0]  # the lent evaluation is no run's


def test_the_scaling_bench_times_a_worker_s_imports_in_a_fresh_interpreter() -> None:
    from bench.scaling import worker_import_s

    seconds = worker_import_s(repeat=1)
    assert 0.05 < seconds < 60  # torch and the training modules: never free, never minutes


def test_the_startup_bench_times_a_fresh_trainer_to_its_first_iteration(tmp_path: Path) -> None:
    from bench import trainer_startup

    run = trainer_startup.probe(trainer_startup.ROOT)
    phases = [run[k] for k in trainer_startup.PHASES[:-1]]
    assert all(0 < s < 120 for s in phases)
    assert run["total_s"] == pytest.approx(sum(phases))
    assert run["dynamo"] is False, "training imports torch._dynamo again"
    faster = {**run, "total_s": run["total_s"] / 2}
    s = trainer_startup.summary([run, faster, run])
    assert s["median_total_s"] == run["total_s"]
    assert s["range_total_s"] == [run["total_s"] / 2, run["total_s"]]
    assert trainer_startup.main(["--repeat", "0"]) == 2
    assert trainer_startup.main(["--against", "no-such-revision", "--repeat", "1"]) == 2


def test_another_commit_is_checked_out_for_the_block_and_removed_after(tmp_path: Path) -> None:
    from bench.common import commit_of, worktree

    head = commit_of("HEAD")
    assert head is not None and len(head) == 40
    assert commit_of("no-such-revision") is None
    with worktree(head, tmp_path / "other") as tree:
        assert (tree / "workers" / "train.py").is_file()
    assert not (tmp_path / "other").exists()


def test_thesis_reference_sets_orch_beside_table_5_3_and_checks_the_targets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bench import thesis_reference

    def point(it: int, source: float, per_mass: dict[int, float]) -> dict[str, object]:
        return {"iteration": it, "timesteps": it * 32768, "eval_return": source,
                "train_return": source - 100.0,
                "targets": {f"hopper?torso_mass={m}": x for m, x in per_mass.items()}}  # fmt: skip

    def results(path: Path, setting: str, curves: list[list[dict[str, object]]]) -> str:
        runs = [{"run": {"seed": s, "setting": setting}, "curve": c} for s, c in enumerate(curves)]
        path.write_text(json.dumps({"runs": runs}))
        return str(path)

    everywhere = dict.fromkeys(range(1, 9), 2600.0)
    heavy_short = {**everywhere, 6: 2000.0, 8: 1400.0}
    met = [point(150, 3000.0, heavy_short), point(170, 3100.0, everywhere), point(310, 900.0, everywhere)]
    missed = [point(150, 3000.0, heavy_short), point(400, 3300.0, {**everywhere, 6: 3500.0})]
    acc = results(tmp_path / "acc.json", "acc", [met, missed])
    ppo = results(tmp_path / "ppo.json", "ppo", [[point(10, 500.0, {}), point(20, 3050.0, {})]])
    assert thesis_reference.main(["--acc-rarl", acc, "--ppo", ppo, "--every", "100"]) == 0
    out = capsys.readouterr().out
    assert "| 6 | 170: 3,172 ± 490 | 2,600 | 2,000 | 2,600 (170) | 3,500 (400) |" in out
    assert "| ACC-RARL, seed 0 | yes | 170, 310 |" not in out  # 310 is past the target's iteration
    assert "| ACC-RARL, seed 0 | yes | 170 | it 170: every mass met (least margin 100) |" in out
    assert "| ACC-RARL, seed 1 | no | – | it 150: mass 6 short by 500 |" in out  # its 400 comes too late
    assert "| PPO, seed 0 | yes | it 20 (0.7M steps) | best 3,050 (it 20) |" in out
    curves = out[out.index("Fig. 5.3 (the deterministic") : out.index("Targets")]
    evaluated, trained = curves.split("Fig. 5.3 (the training return")
    assert "| ACC-RARL, 0 | 3,000 | 3,100 | 900 | – | 3,100 (170) |" in evaluated  # the nearest snapshots
    assert "| ACC-RARL, 0 | 2,900 | 3,000 | 800 | – | 3,000 (170) |" in trained
    assert "| PPO, 0 | – | – | – | – | 3,050 (20) |" in evaluated  # no column past its last snapshot
    both = tmp_path / "both.json"
    both.write_text(
        json.dumps(
            {"runs": json.loads(Path(acc).read_text())["runs"] + json.loads(Path(ppo).read_text())["runs"]}
        )
    )
    with pytest.raises(SystemExit, match="several settings"):
        thesis_reference.main(["--acc-rarl", str(both)])


def test_thesis_reference_reports_each_runs_largest_kl_and_its_fall(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bench import thesis_reference

    def point(it: int, source: float, kl: float, entropy: float) -> dict[str, object]:
        return {"iteration": it, "timesteps": it * 32768, "eval_return": source, "train_return": source,
                "approx_kl_max": kl, "entropy": entropy, "targets": {}}  # fmt: skip

    falls = [point(100, 3100.0, 0.2, 1.0), point(200, 40.0, 7.5, -2.0), point(300, 900.0, 1.5, -3.5),
             point(400, 10.0, 30.0, -6.0)]  # fmt: skip
    holds = [point(100, 2000.0, 0.1, 1.0), point(200, 2900.0, float("nan"), 0.5),
             point(300, 2950.0, 0.3, 0.2)]  # fmt: skip
    runs = [{"run": {"seed": s, "setting": "acc"}, "curve": c} for s, c in enumerate([falls, holds])]
    acc = tmp_path / "acc.json"
    acc.write_text(json.dumps({"runs": runs}))
    assert thesis_reference.main(["--acc-rarl", str(acc), "--by-iteration", "300"]) == 0
    out = capsys.readouterr().out
    table = out[out.index("Stability (up to iteration 300)") :]
    # iteration 400 is past --by-iteration: its KL of 30 and return of 10 are not counted
    falling = "| ACC-RARL, 0 | 7.5 (window ending 200) | 2 of 3 | -3.50 | 40 (it 200) | 900 (it 300) |"
    holding = "| ACC-RARL, 1 | 0.3 (window ending 300) | 0 of 2 | 0.20 | never at 3,000 | 2,950 (it 300) |"
    assert falling in table
    assert holding in table
