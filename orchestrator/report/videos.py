"""`orch report --videos`: a short clip of the best snapshot on each target, embedded in the page.

The best snapshot on a target is the (run, iteration) with the highest mean return there. Its clip is
the deterministic rollout `orch render` writes (`workers.video`), as a GIF in the page itself.
"""

from __future__ import annotations

import base64
import html
import tempfile
from dataclasses import dataclass
from pathlib import Path

from db.results import ExperimentResults
from orchestrator.errors import OrchError
from orchestrator.report.numbers import fmt
from orchestrator.report.page import Page, Section, heading

CLIP_STEPS = 400
CLIP_SIZE = (320, 240)


@dataclass(frozen=True)
class Clip:
    target: str
    run_id: int
    seed: int
    iteration: int
    evaluated_return: float
    """the snapshot's mean return on the target in its evaluation"""
    clip_return: float
    """the return within the clip (seed 0, at most CLIP_STEPS steps)"""
    gif: bytes


def best_snapshot_videos(
    results: ExperimentResults, store_url: str, *, steps: int = CLIP_STEPS
) -> list[Clip]:
    """One clip per evaluated target, of its best snapshot. Raises OrchError without a GL backend."""
    from workers.envs.render import NoGLBackendError
    from workers.video import render_video

    seed_of = {r.id: r.seed for r in results.runs}
    best: dict[str, tuple[float, int, int, str]] = {}
    for e in results.evaluations:
        if e.uri and (e.target not in best or e.mean_return > best[e.target][0]):
            best[e.target] = (e.mean_return, e.run_id, e.iteration, e.uri)
    order = [t for t in results.targets if t in best] + sorted(set(best) - set(results.targets))
    clips = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, target in enumerate(order):
            mean, run_id, iteration, uri = best[target]
            out = Path(tmp) / f"{i}.gif"
            try:
                video = render_video(
                    store_url, uri, target, out, steps=steps, width=CLIP_SIZE[0], height=CLIP_SIZE[1]
                )
            except NoGLBackendError as exc:
                raise OrchError(str(exc)) from None
            clips.append(
                Clip(
                    target,
                    run_id,
                    seed_of.get(run_id, 0),
                    iteration,
                    mean,
                    video.episode_return,
                    out.read_bytes(),
                )
            )
    return clips


def _videos(page: Page) -> str | None:
    clips = page.extras.get("videos")
    if not clips:
        return None
    label_of = {r: c.label for c in page.data.configs for r in c.run_ids}
    cells = []
    for clip in clips:  # type: ignore[attr-defined]
        data = base64.b64encode(clip.gif).decode("ascii")
        caption = (
            f"<b>{html.escape(clip.target)}</b><br>{html.escape(label_of.get(clip.run_id, '?'))}, seed "
            f"{clip.seed}, iteration {clip.iteration}: evaluated {fmt(clip.evaluated_return)}; "
            f"{fmt(clip.clip_return)} in this clip"
        )
        cells.append(
            f"<figure class='clip'><img alt='{html.escape(clip.target)}' src='data:image/gif;base64,{data}'>"
            f"<figcaption>{caption}</figcaption></figure>"
        )
    return "".join(
        [
            heading("videos", "The best snapshot on each target"),
            f"<p>Seed-0 rollouts of at most {CLIP_STEPS} steps, deterministic, as `orch render` "
            "writes them.</p>",
            f"<div class='clips'>{''.join(cells)}</div>",
        ]
    )


VIDEO_SECTION = Section("videos", "videos", _videos)
