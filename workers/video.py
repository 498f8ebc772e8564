"""A snapshot's deterministic rollout in a target env as a video (.mp4 or .gif), rendered headless.

MuJoCo picks its OpenGL backend from MUJOCO_GL when it is first imported, so the rollout runs in a
child process (`python -m workers.video`) for each backend in turn, as `workers.envs.render` does:
the user's MUJOCO_GL, then EGL, then OSMesa. The target's name, the step and the return so far are
burned into every frame. The rollout is evaluation's seed-`seed` stream: `env.reset(seed=seed)`, the
policy's mean action clipped to the action bounds, until the episode ends or `steps` steps.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

from workers.envs.render import BACKENDS, NO_GL_EXIT, NO_GL_HINT, NoGLBackendError

FORMATS = (".mp4", ".gif")
WRITE_FAILED_EXIT = 4
"""the rendering child's exit code when the video could not be written (its one-line reason on stderr)"""
FPS = 30
"""frames per second aimed at; frames are every k-th env step so that the video plays in real time"""


class VideoWriteError(OSError):
    """The video could not be written (a full disk, a path that cannot be a file): nothing was left."""


@dataclass(frozen=True)
class Video:
    path: str
    frames: int
    steps: int
    """env steps played"""
    episode_return: float
    ended: bool
    """the episode ended (terminated or truncated) before `steps`"""
    width: int
    height: int
    fps: float
    backend: str


def render_video(
    store_url: str,
    uri: str,
    target: str,
    out: Path,
    *,
    steps: int = 1000,
    seed: int = 0,
    width: int = 480,
    height: int = 360,
    fps: int = FPS,
    every: int | None = None,
) -> Video:
    """Write the rollout's video to `out` (.mp4 or .gif). Raises NoGLBackendError with an install hint."""
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"video file must end in {' or '.join(FORMATS)}, got {out.name!r}")
    user = os.environ.get("MUJOCO_GL")
    backends = [user, *[b for b in BACKENDS if b != user]] if user else list(BACKENDS)
    args = {
        "store_url": store_url,
        "uri": uri,
        "target": target,
        "out": str(out),
        "steps": steps,
        "seed": seed,
        "width": width,
        "height": height,
        "fps": fps,
        "every": every,
    }
    root = str(Path(__file__).resolve().parents[1])
    tried: list[str] = []
    for backend in backends:
        env = {**os.environ, "MUJOCO_GL": backend}
        if backend in ("egl", "osmesa"):
            env["PYOPENGL_PLATFORM"] = backend
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        cmd = [sys.executable, "-m", "workers.video", json.dumps(args)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if proc.returncode == 0:
            return Video(**json.loads(proc.stdout.strip().splitlines()[-1]))
        if proc.returncode == WRITE_FAILED_EXIT:
            lines = proc.stderr.strip().splitlines()
            raise VideoWriteError(lines[-1] if lines else f"cannot write {out}")
        if proc.returncode != NO_GL_EXIT:
            raise RuntimeError(f"rendering failed with MUJOCO_GL={backend}: {proc.stderr.strip()[-2000:]}")
        tried.append(backend)
    raise NoGLBackendError(NO_GL_HINT.format(tried=", ".join(tried)))


def _caption(frame: Any, lines: Sequence[str]) -> Any:
    """`frame` (an RGB array) as a PIL image with `lines` drawn in its top-left corner."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    size = max(10, image.height // 24)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        font = ImageFont.load_default()
    y: float = 4
    for line in lines:
        box = draw.textbbox((6, y), line, font=font)
        draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
        draw.text((6, y), line, fill=(255, 255, 255), font=font)
        y = box[3] + 5
    return image


def _rollout(args: dict[str, Any]) -> Video:
    import mujoco
    import numpy as np
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    from workers.envs import make
    from workers.policy import load_snapshot_policy

    target, out = args["target"], Path(args["out"])
    env = make(target)
    policy = load_snapshot_policy(args["store_url"], args["uri"], env=env)
    mujoco_env = cast(MujocoEnv, env.unwrapped)
    model, data = mujoco_env.model, mujoco_env.data
    dt = float(mujoco_env.dt)
    every = args["every"] or max(1, round(1.0 / (dt * args["fps"])))
    fps = 1.0 / (dt * every)
    width, height = args["width"], args["height"]
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    renderer = mujoco.Renderer(model, height, width)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.distance = 3.0 if target.startswith("hopper") else 4.0
    camera.azimuth = 90.0
    camera.elevation = -10.0

    frames = []
    episode_return, played, ended = 0.0, 0, False

    def frame() -> None:
        camera.lookat[:] = data.subtree_com[1]
        renderer.update_scene(data, camera)
        lines = [target, f"step {played}   return {episode_return:.1f}"]
        frames.append(np.asarray(_caption(renderer.render(), lines)))

    obs, _ = env.reset(seed=args["seed"])
    frame()
    while played < args["steps"] and not ended:
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        episode_return += float(reward)
        played += 1
        ended = bool(terminated or truncated)
        if played % every == 0 or ended or played == args["steps"]:
            frame()
    renderer.close()
    env.close()
    write_frames(frames, out, fps)
    return Video(
        path=str(out),
        frames=len(frames),
        steps=played,
        episode_return=episode_return,
        ended=ended,
        width=width,
        height=height,
        fps=fps,
        backend=os.environ.get("MUJOCO_GL", ""),
    )


def write_frames(frames: Sequence[Any], out: Path, fps: float) -> None:
    """Write `frames` (RGB arrays) to `out` as its suffix says, whole or not at all.

    They go to a temporary file beside `out`, which is read back (every frame must be there) and only
    then renamed to `out`, so a full disk or a killed process never leaves a file that looks written.
    Raises VideoWriteError with the reason; the temporary file is removed.
    """
    import imageio.v2 as imageio

    tmp = out.with_name(f".{out.stem}.{os.getpid()}.partial{out.suffix}")
    try:
        if out.suffix.lower() == ".gif":
            images = [_caption(f, []) for f in frames]
            images[0].save(
                tmp,
                save_all=True,
                append_images=images[1:],
                duration=round(1000 / fps),
                loop=0,
                optimize=False,
            )
            from PIL import Image

            with Image.open(tmp) as written:
                found = int(getattr(written, "n_frames", 1))  # a GIF's frames (PIL's ImageFile lacks it)
        else:
            # libx264 needs even sizes; macro_block_size=1 keeps ours as they are
            with imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1, quality=7) as writer:
                for f in frames:
                    writer.append_data(f)
            with imageio.get_reader(tmp) as reader:
                found = cast(Any, reader).count_frames()  # the ffmpeg reader's
        if found != len(frames):
            raise VideoWriteError(f"cannot write {out}: {found} of its {len(frames)} frames read back")
        os.replace(tmp, out)
    except Exception as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, VideoWriteError):
            raise
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc).splitlines()[0]
        raise VideoWriteError(f"cannot write {out}: {reason}") from exc


def main(argv: Sequence[str]) -> int:
    """Child-process entry: `python -m workers.video ARGS_JSON`; prints the Video as JSON."""
    args = json.loads(argv[0])
    try:
        import mujoco

        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception as e:  # any failure to get a GL context means "try the next backend"
        print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {e}", file=sys.stderr)
        return NO_GL_EXIT
    try:
        video = _rollout(args)
    except VideoWriteError as exc:
        print(str(exc), file=sys.stderr)
        return WRITE_FAILED_EXIT
    print(json.dumps(asdict(video)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
