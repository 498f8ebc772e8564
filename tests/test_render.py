"""Watching a policy: a snapshot as a policy callable (its actions are the evaluation's), and
`orch render`'s video of its rollout (frame count and size)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from db.models import Experiment, ExperimentStatus, Role, Run, RunStatus, Snapshot
from db.results import find_snapshot
from db.session import Database
from db.store import SnapshotStore
from orchestrator.cli import app
from orchestrator.policies import load_policy
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.envs import make
from workers.evaluate import evaluate
from workers.jobs import SnapshotToEvaluate
from workers.policy import load_snapshot_policy
from workers.snapshot import policy_state, write_snapshot
from workers.video import render_video

HOPPER_OBS, HOPPER_ACT = 11, 3


def hopper_snapshot(store: SnapshotStore, seed: int = 3) -> str:
    """A snapshot of a seeded untrained Hopper policy with a non-trivial normaliser."""
    policy = GaussianPolicy(HOPPER_OBS, HOPPER_ACT, generator=torch.Generator().manual_seed(seed))
    rms = RunningMeanStd(HOPPER_OBS)
    rms.update(np.random.default_rng(seed).normal(0.5, 2.0, size=(64, HOPPER_OBS)))
    tensors, metadata = policy_state(policy, rms)
    return write_snapshot(store, tensors, metadata).uri


def record_snapshot(database: Database, uri: str, iteration: int = 5) -> None:
    with database.session() as s:
        exp = Experiment(
            name="tiny", spec_yaml="", source="hopper", evaluate_json="{}", status=ExperimentStatus.FINISHED
        )
        s.add(exp)
        s.flush()
        run = Run(
            experiment_id=exp.id,
            key="tiny-ppo-0",
            algorithm="ppo",
            clip=0.2,
            seed=0,
            config_json=json.dumps({"algorithm": "ppo"}),
            status=RunStatus.FINISHED,
            total_iterations=iteration,
            total_timesteps=iteration * 100,
        )
        s.add(run)
        s.flush()
        s.add(
            Snapshot(
                run_id=run.id,
                role=Role.PROTAGONIST,
                iteration=iteration,
                timesteps=iteration * 100,
                uri=uri,
                sha256="0" * 64,
                bytes=1,
            )
        )


def rollout_returns(policy, target: str, seed: int, steps: int) -> list[float]:  # type: ignore[no-untyped-def]
    """Evaluation's seed-`seed` stream played with `policy`: the returns of its finished episodes."""
    env = make(target)
    obs, _ = env.reset(seed=seed)
    returns, running = [], 0.0
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        running += float(reward)
        if terminated or truncated:
            returns.append(running)
            running = 0.0
            obs, _ = env.reset()
    env.close()
    return returns


def test_loaded_policy_acts_as_the_evaluation(store: SnapshotStore) -> None:
    uri = hopper_snapshot(store)
    env = make("hopper?torso_mass=6")
    policy = load_snapshot_policy(store.url, uri, env=env)
    env.close()
    [result] = evaluate(store.url, [SnapshotToEvaluate(1, uri)], "hopper?torso_mass=6", 2, 300)
    for seed in (0, 1):
        evaluated = [e.return_ for e in result.episodes if e.seed == seed and e.complete]
        assert evaluated, "the untrained hopper should fall within 300 steps"
        assert rollout_returns(policy, "hopper?torso_mass=6", seed, 300) == evaluated  # bit for bit
    # a batch acts row by row as single observations do, within the action bounds
    obs = np.random.default_rng(0).normal(size=(5, HOPPER_OBS)) * 3
    batch = policy(obs)
    assert batch.shape == (5, HOPPER_ACT) and np.all(np.abs(batch) <= 1)
    assert np.array_equal(np.stack([policy(o) for o in obs]), batch)


def test_policy_for_the_wrong_env_is_refused(store: SnapshotStore) -> None:
    uri = hopper_snapshot(store)
    env = make("humanoid")
    with pytest.raises(ValueError, match="obs_dim=11"):
        load_snapshot_policy(store.url, uri, env=env)
    env.close()


def test_policy_by_experiment_run_and_iteration(db: Database, store: SnapshotStore) -> None:
    uri = hopper_snapshot(store)
    record_snapshot(db, uri)
    policy, ref = load_policy("tiny", run="tiny-ppo-0", db_url=db.url, store_url=store.url, target="hopper")
    assert (ref.iteration, ref.uri, ref.run_id) == (5, uri, 1)
    assert policy(np.zeros(HOPPER_OBS)).shape == (HOPPER_ACT,)
    with db.session() as s:
        assert find_snapshot(s, "tiny", "1", 5).uri == uri
    from db.errors import NotFoundError

    with db.session() as s, pytest.raises(NotFoundError, match="has 5"):
        find_snapshot(s, "tiny", "1", 7)


def test_video_has_one_frame_per_shown_step_at_its_size(store: SnapshotStore, tmp_path: Path) -> None:
    from PIL import Image

    uri = hopper_snapshot(store)
    out = tmp_path / "hop.gif"
    video = render_video(store.url, uri, "hopper", out, steps=12, width=96, height=64, every=1)
    assert video.frames == video.steps + 1  # the first observation, then one per step
    with Image.open(out) as gif:
        assert gif.size == (96, 64)
        assert gif.n_frames == video.frames
    # its return is the evaluation stream's (the same seed-0 episode, possibly cut at 12 steps)
    env = make("hopper")
    policy = load_snapshot_policy(store.url, uri, env=env)
    obs, _ = env.reset(seed=0)
    expected = 0.0
    for _ in range(video.steps):
        obs, reward, *_ = env.step(policy(obs))
        expected += float(reward)
    assert video.episode_return == pytest.approx(expected, rel=1e-12)


def test_cli_renders_an_mp4(db: Database, store: SnapshotStore, tmp_path: Path) -> None:
    import imageio.v3 as iio

    uri = hopper_snapshot(store)
    record_snapshot(db, uri)
    out = tmp_path / "hop.mp4"
    args = ["render", "tiny", "--run", "1", "--iteration", "5", "--target", "hopper?torso_mass=6"]
    args += ["-o", str(out), "--steps", "20", "--width", "80", "--height", "60"]
    result = CliRunner().invoke(app, [*args, "--db", db.url, "--store", store.url])
    assert result.exit_code == 0, result.output + result.stderr
    assert "hopper?torso_mass=6" in result.output and "return" in result.output
    frames = np.stack(list(iio.imiter(out)))
    assert frames.shape[1:3] == (60, 80)
    shown = int(result.output.split(" frames")[0].rsplit(" ", 1)[1])
    assert frames.shape[0] == shown


def test_cli_render_bad_input_is_exit_2(db: Database, store: SnapshotStore, tmp_path: Path) -> None:
    record_snapshot(db, hopper_snapshot(store))
    base = ["render", "tiny", "--run", "1", "--db", db.url, "--store", store.url]
    wrong_suffix = CliRunner().invoke(app, [*base, "-o", str(tmp_path / "x.avi")])
    assert wrong_suffix.exit_code == 2 and ".mp4 or .gif" in wrong_suffix.stderr
    no_run = CliRunner().invoke(
        app, ["render", "tiny", "--run", "9", "-o", str(tmp_path / "x.gif"), "--db", db.url]
    )
    assert no_run.exit_code == 2 and "no run '9'" in no_run.stderr
    bad_target = CliRunner().invoke(app, [*base, "--target", "hopper?mass=3", "-o", str(tmp_path / "x.gif")])
    assert bad_target.exit_code == 2 and "bad target" in bad_target.stderr


def test_no_gl_backend_is_one_clear_error(
    db: Database, store: SnapshotStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import workers.video

    record_snapshot(db, hopper_snapshot(store))
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(workers.video, "BACKENDS", ("no-such-gl",))
    args = [
        "render",
        "tiny",
        "--run",
        "1",
        "-o",
        str(tmp_path / "x.gif"),
        "--db",
        db.url,
        "--store",
        store.url,
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1
    assert result.stderr.splitlines()[0].startswith("error: no OpenGL backend for headless rendering")
    assert "libosmesa6" in result.stderr and not (tmp_path / "x.gif").exists()


@pytest.mark.slow  # two 400-step clips rendered in child processes: ~15 s on a quiet box, more under load
def test_report_embeds_a_clip_of_the_best_snapshot_per_target(
    db: Database, store: SnapshotStore, tmp_path: Path
) -> None:
    import base64
    import io
    import re

    from PIL import Image

    from db.models import Evaluation, ExperimentTarget, TargetEnv
    from orchestrator.report import figure_count

    worse, better = hopper_snapshot(store, seed=3), hopper_snapshot(store, seed=4)
    record_snapshot(db, worse, iteration=5)
    with db.session() as s:
        s.add(
            Snapshot(
                run_id=1,
                role=Role.PROTAGONIST,
                iteration=6,
                timesteps=600,
                uri=better,
                sha256="0" * 64,
                bytes=1,
            )
        )
        s.flush()
        for name in ("hopper", "hopper?torso_mass=6"):
            env = TargetEnv(name=name, base="hopper", params_json="{}")
            s.add(env)
            s.flush()
            s.add(ExperimentTarget(experiment_id=1, target_env_id=env.id))
            for snapshot_id, mean in ((1, 10.0), (2, 20.0 if name == "hopper" else 5.0)):
                s.add(
                    Evaluation(
                        snapshot_id=snapshot_id,
                        target_env_id=env.id,
                        episodes=1,
                        mean_return=mean,
                        std_return=0.0,
                        mean_length=10.0,
                    )
                )
    out = tmp_path / "r.html"
    args = ["report", "tiny", "--videos", "-o", str(out), "--db", db.url, "--store", store.url]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output + result.stderr
    page = out.read_text()
    gifs = re.findall(r"src='data:image/gif;base64,([^']+)'", page)
    assert len(gifs) == 2 and "href='#videos'" in page
    with Image.open(io.BytesIO(base64.b64decode(gifs[0]))) as gif:
        assert gif.size == (320, 240) and gif.n_frames > 1
    # the best snapshot on each target: iteration 6 on the source, iteration 5 on the heavy torso
    assert re.findall(r"iteration (\d+): evaluated", page) == ["6", "5"]
    assert figure_count(page) == figure_count(build_plain(db))


def build_plain(db: Database) -> str:
    from db.results import experiment_results
    from orchestrator.report import build_report

    with db.session() as s:
        return build_report(experiment_results(s, "tiny"), reps=100)
