"""bench/compute_limit: the products a PPO iteration cannot skip, counted by hand on a tiny network,
and the limit they set."""

from __future__ import annotations

import pytest

from bench import compute_limit as cl


def tiny() -> list[cl.Product]:
    # obs 2 -> 3 -> act 1 (the critic 2 -> 3 -> 1); 4 envs x 2 steps in 2 processes; minibatch 4, 1 epoch
    return cl.iteration_products(
        obs_dim=2, act_dim=1, hidden=[3], num_envs=4, horizon=2, minibatch=4, epochs=1, processes=2
    )


def test_the_products_of_one_iteration_by_part_shape_and_count() -> None:
    by_part: dict[str, list[tuple[tuple[int, int, int], int]]] = {}
    for p in tiny():
        by_part.setdefault(p.part, []).append((p.shape, p.count))
    # each process computes the means of its 2 envs, at each of the 2 steps
    assert by_part["rollout policy"] == [((2, 2, 3), 2), ((2, 3, 1), 2)]
    # the critic's values of the 8 collected observations, once
    assert by_part["rollout values"] == [((8, 2, 3), 1), ((8, 3, 1), 1)]
    # 2 minibatch steps; per net: forward, weight gradients, the second layer's input gradient
    per_net = [((4, 2, 3), 2), ((4, 3, 1), 2), ((2, 4, 3), 2), ((3, 4, 1), 2), ((4, 1, 3), 2)]
    assert by_part["update"] == per_net + per_net
    assert {p.library for p in tiny() if p.part == "rollout policy"} == {"numpy"}


def test_the_floating_point_work_worked_out_by_hand() -> None:
    # rollout policy 2 x 2 x (2*2*3 + 2*3*1) = 72; values 2 x (8*2*3 + 8*3*1) = 144;
    # update 2 steps x 2 nets x 2 x (4*2*3 + 4*3*1 + 2*4*3 + 3*4*1 + 4*1*3) = 672
    assert cl.flops(tiny()) == 72 + 144 + 672


def test_the_floor_sums_each_part_at_its_measured_times_and_sets_the_limit() -> None:
    products = tiny()
    timed = {(p.shape, p.library): 1e-3 for p in products}
    parts = cl.floor_seconds(products, timed)
    assert parts == pytest.approx({"rollout policy": 4e-3, "rollout values": 2e-3, "update": 20e-3})
    # 8 steps at 100 steps/s take 0.08 s; with 0.02 s of products the iteration takes 0.1 s
    assert cl.compute_limit(8, 100.0, 0.02) == pytest.approx(80.0)


def test_a_minibatch_larger_than_the_batch_is_the_whole_batch() -> None:
    products = cl.iteration_products(
        obs_dim=2, act_dim=1, hidden=[3], num_envs=4, horizon=2, minibatch=100, epochs=3, processes=1
    )
    update = [p for p in products if p.part == "update"]
    assert {p.count for p in update} == {3} and update[0].shape == (8, 2, 3)


def test_bad_dimensions_are_refused() -> None:
    with pytest.raises(ValueError, match="positive"):
        cl.iteration_products(
            obs_dim=2, act_dim=1, hidden=[3], num_envs=0, horizon=2, minibatch=4, epochs=1, processes=1
        )


@pytest.mark.parametrize("library", ["torch", "numpy"])
def test_a_product_is_timed_in_its_library(library: str) -> None:
    seconds = cl.time_product((16, 64, 64), library, threads=1, min_s=0.001, repeats=2)
    assert 0 < seconds < 0.01
    with pytest.raises(ValueError, match="unknown library"):
        cl.time_product((1, 1, 1), "jax", threads=1)


@pytest.mark.parametrize("library", ["torch", "numpy"])
def test_a_product_is_timed_in_either_layout(library: str) -> None:
    seconds = cl.time_product((64, 16, 2), library, threads=1, layout="transposed", min_s=0.001, repeats=2)
    assert 0 < seconds < 0.01
    with pytest.raises(ValueError, match="unknown layout"):
        cl.time_product((1, 1, 1), library, threads=1, layout="columns")


def test_the_floor_takes_each_products_fastest_layout_and_thread_count() -> None:
    calls: list[tuple[tuple[int, int, int], str, int, str]] = []
    fake = {
        # a thin product: fastest transposed on 2 threads
        ((8, 4, 1), "direct"): {1: 5.0, 2: 4.0},
        ((8, 4, 1), "transposed"): {1: 3.0, 2: 2.0},
        # a square one: fastest direct on 1
        ((4, 4, 4), "direct"): {1: 1.0, 2: 1.5},
        ((4, 4, 4), "transposed"): {1: 1.2, 2: 1.7},
    }

    def timer(shape: tuple[int, int, int], library: str, *, threads: int, layout: str) -> float:
        calls.append((shape, library, threads, layout))
        return fake[(shape, layout)][threads] + (10.0 if library == "numpy" else 0.0)

    products = [
        cl.Product("update", (8, 4, 1), 3, "torch"),
        cl.Product("update", (4, 4, 4), 2, "torch"),
        cl.Product("rollout policy", (8, 4, 1), 1, "numpy"),
        cl.Product("update", (8, 4, 1), 5, "torch"),  # a shape seen before is not timed again
    ]
    timed = cl.measure(products, threads=2, timer=timer)
    assert timed == {((8, 4, 1), "torch"): 2.0, ((4, 4, 4), "torch"): 1.0, ((8, 4, 1), "numpy"): 13.0}
    assert len(calls) == 4 + 4 + 2
    assert {threads for _, library, threads, _ in calls if library == "numpy"} == {1}
    calls.clear()  # one core: one thread count
    cl.measure(products[:1], threads=1, timer=timer)
    assert len(calls) == 2


def test_an_evaluation_job_computes_every_streams_policy_mean_at_every_step() -> None:
    # 6 streams (S snapshots x E seeds), obs 2 -> 3 -> act 1, 5 steps
    products = cl.evaluation_products(obs_dim=2, act_dim=1, hidden=[3], streams=6, steps=5, library="numpy")
    assert [(p.part, p.shape, p.count) for p in products] == [
        ("evaluation policy", (6, 2, 3), 5),
        ("evaluation policy", (6, 3, 1), 5),
    ]
    assert cl.flops(products) == 5 * 2 * (6 * 2 * 3 + 6 * 3 * 1)
    with pytest.raises(ValueError, match="positive"):
        cl.evaluation_products(obs_dim=2, act_dim=1, hidden=[3], streams=0, steps=5, library="numpy")


def test_the_evaluation_floor_takes_each_shapes_faster_library(monkeypatch: pytest.MonkeyPatch) -> None:
    from bench import eval_throughput

    def measure(products: list[cl.Product], *, threads: int) -> dict[tuple[cl.Shape, str], float]:
        assert threads == 1  # an evaluation job is one thread
        # numpy faster on the first layer, torch on the others
        return {
            (p.shape, p.library): (1.0 if (i == 0) == (p.library == "numpy") else 3.0)
            for i, p in enumerate(products)
        }

    monkeypatch.setattr(cl, "measure", measure)
    # Hopper's policy (11 -> 64 -> 64 -> 3): 3 layers at 1 s each, 10 steps
    assert eval_throughput.forward_floor_seconds(streams=4, steps=10) == pytest.approx(30.0)


def test_the_evaluation_bench_reports_both_compute_bound_limits() -> None:
    from bench import eval_throughput

    result = eval_throughput.main(
        ["--snapshots", "2", "--seeds", "2", "--steps", "32", "--random-seconds", "0.2"]
    )
    assert result["replay_exact"] and len(result["process_floor_s"]) == len(result["process_eval_s"]) == 2
    # products cost time, so the compute-bound limit is below the stepping one
    assert 0 < result["compute_limit_steps_per_s"] <= result["limit_steps_per_s"]
    # the slower share bounds a split: its limit is at most the sum of the shares' rates
    assert result["split_compute_limit_steps_per_s"] <= result["compute_limit_steps_per_s"] + 1
    assert result["fraction_of_split_compute_limit"] >= result["fraction_of_compute_limit"] - 1e-3
