"""`orch render`: watch a snapshot: its deterministic rollout in a target env as a video."""

from __future__ import annotations

from pathlib import Path

import typer

from orchestrator.commands.common import (
    DbOption,
    StoreOption,
    existing_database,
    naming_experiment,
    out_console,
    settings_from,
    shows_errors,
)
from orchestrator.errors import BadInputError, OrchError


class RenderError(OrchError):
    """No headless OpenGL backend, or the renderer failed."""


@shows_errors
def render_command(
    experiment: str = typer.Argument(..., help="The experiment the snapshot belongs to."),
    run: str = typer.Option(..., "--run", help="Run id or key (`orch status EXPERIMENT` lists them)."),
    iteration: int | None = typer.Option(None, "--iteration", help="Snapshot iteration (default: the last)."),
    target: str | None = typer.Option(
        None, "--target", help="Target env (default: the experiment's source)."
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Video file: .mp4 or .gif."),
    steps: int = typer.Option(
        1000, "--steps", min=1, help="Most env steps to play (the episode may end first)."
    ),
    seed: int = typer.Option(0, "--seed", min=0, help="Env seed: evaluation's seed-i stream."),
    width: int = typer.Option(480, "--width", min=16, help="Frame width in pixels."),
    height: int = typer.Option(360, "--height", min=16, help="Frame height in pixels."),
    db: str | None = DbOption,
    store: str | None = StoreOption,
) -> None:
    """A snapshot's deterministic rollout as a video, with the target and the return in each frame."""
    from db.results import find_snapshot
    from workers.envs.render import NoGLBackendError
    from workers.video import FORMATS, VideoWriteError, render_video

    if output.suffix.lower() not in FORMATS:
        raise BadInputError(f"cannot write {output.name!r}: not a video file", hint="end it in .mp4 or .gif")
    if not output.parent.is_dir():
        raise BadInputError(f"cannot write {output}: no directory {output.parent}")
    if output.is_dir():
        raise BadInputError(f"cannot write {output}: it is a directory", hint="name a file in it")
    settings = settings_from(db, store)
    database = existing_database(settings)
    try:
        with naming_experiment(database, settings, experiment), database.session() as s:
            ref = find_snapshot(s, experiment, run, iteration)
            if target is None:
                from db.queries import get_experiment

                target = get_experiment(s, experiment).source
    finally:
        database.dispose()
    from workers.envs import make
    from workers.envs.errors import EnvParamError

    try:
        make(target).close()
    except EnvParamError as exc:
        raise BadInputError(f"bad target {target!r}: {exc}", hint="`orch envs` lists the envs") from None
    try:
        video = render_video(
            settings.store_url, ref.uri, target, output, steps=steps, seed=seed, width=width, height=height
        )
    except NoGLBackendError as exc:
        raise RenderError(str(exc)) from None
    except VideoWriteError as exc:
        raise RenderError(str(exc), hint="check the disk's free space and the path") from None
    ended = ", episode ended" if video.ended else ""
    out_console().print(
        f"{ref.run_key} iteration {ref.iteration} on [bold]{target}[/]: return {video.episode_return:.1f} "
        f"over {video.steps} steps{ended}; {video.frames} frames ({video.width}x{video.height}, "
        f"{video.fps:.1f} fps) written to {output}"
    )
