"""Load any snapshot of an experiment as a policy callable, for use outside orch:

    from orchestrator.policies import load_policy
    policy, ref = load_policy("quickstart", run="1", iteration=5, target="hopper")
    action = policy(obs)          # deterministic, with the snapshot's normaliser

`run` is a run id or key (`orch status EXP` lists them); `iteration` None takes the run's last
snapshot. The database and store default to $ORCH_DB_URL / $ORCH_STORE_URL, as every command's.
"""

from __future__ import annotations

from db.results import SnapshotRef, find_snapshot
from db.session import Database
from orchestrator.settings import Settings
from workers.policy import SnapshotPolicy, load_snapshot_policy


def snapshot_ref(
    experiment: str, *, run: str | int, iteration: int | None = None, db_url: str | None = None
) -> SnapshotRef:
    """Where the protagonist snapshot of `run` at `iteration` is. Raises db.errors.NotFoundError."""
    settings = Settings.resolve(db_url=db_url)
    database = Database(settings.db_url, create=False)
    try:
        with database.session() as s:
            return find_snapshot(s, experiment, str(run), iteration)
    finally:
        database.dispose()


def load_policy(
    experiment: str,
    *,
    run: str | int,
    iteration: int | None = None,
    target: str | None = None,
    db_url: str | None = None,
    store_url: str | None = None,
) -> tuple[SnapshotPolicy, SnapshotRef]:
    """The snapshot's deterministic policy (clipped to `target`'s action bounds if given) and where it is."""
    ref = snapshot_ref(experiment, run=run, iteration=iteration, db_url=db_url)
    settings = Settings.resolve(db_url=db_url, store_url=store_url)
    if target is None:
        return load_snapshot_policy(settings.store_url, ref.uri), ref
    from workers.envs import make

    env = make(target)
    try:
        return load_snapshot_policy(settings.store_url, ref.uri, env=env), ref
    finally:
        env.close()
