"""Headless PNG snapshots of target envs, so researchers can check morphology by eye.

MuJoCo picks its OpenGL backend from MUJOCO_GL when it is first imported, so each backend is tried
in a child process (`python -m workers.envs.render`): EGL, then OSMesa.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import cast

BACKENDS = ("egl", "osmesa")
NO_GL_EXIT = 3
NO_GL_HINT = (
    "no OpenGL backend for headless rendering (tried MUJOCO_GL={tried}); install one: "
    "EGL (Debian/Ubuntu: apt-get install libegl1) or OSMesa (Debian/Ubuntu: apt-get install libosmesa6)"
)
WIDTH, HEIGHT = 640, 480


class NoGLBackendError(RuntimeError):
    """No headless OpenGL backend works on this machine."""


def png_filename(name: str) -> str:
    """File name of a target's PNG: "humanoid?morphology=tall" -> "humanoid__morphology=tall.png"."""
    return name.replace("?", "__").replace("&", "__") + ".png"


def render_targets(names: Sequence[str], out_dir: Path) -> dict[str, Path]:
    """Write one PNG per target name into `out_dir`; raises NoGLBackendError with an install hint."""
    out_dir.mkdir(parents=True, exist_ok=True)
    user = os.environ.get("MUJOCO_GL")
    backends = [user, *[b for b in BACKENDS if b != user]] if user else list(BACKENDS)
    errors: list[str] = []
    for backend in backends:
        env = {**os.environ, "MUJOCO_GL": backend}
        if backend in ("egl", "osmesa"):
            env["PYOPENGL_PLATFORM"] = backend
        # The child must import this package even when it is not installed (run from a checkout).
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        cmd = [sys.executable, "-m", "workers.envs.render", str(out_dir), *names]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if proc.returncode == 0:
            return {n: out_dir / png_filename(n) for n in names}
        if proc.returncode != NO_GL_EXIT:
            raise RuntimeError(f"rendering failed with MUJOCO_GL={backend}: {proc.stderr.strip()}")
        errors.append(backend)
    raise NoGLBackendError(NO_GL_HINT.format(tried=", ".join(errors)))


def _render_all(out_dir: Path, names: Sequence[str]) -> None:
    import mujoco
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    from PIL import Image

    from workers.envs.registry import make

    renderer: mujoco.Renderer | None = None
    for name in names:
        env = make(name)
        mujoco_env = cast(MujocoEnv, env.unwrapped)
        model, data = mujoco_env.model, mujoco_env.data
        mujoco.mj_forward(model, data)
        if renderer is not None:
            renderer.close()
        renderer = mujoco.Renderer(model, HEIGHT, WIDTH)
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        # Side view of the initial pose, looking at the robot's centre of mass.
        camera.lookat[:] = data.subtree_com[1]
        camera.distance = 3.0 if name.startswith("hopper") else 3.5
        camera.azimuth = 90.0
        camera.elevation = -10.0
        renderer.update_scene(data, camera)
        Image.fromarray(renderer.render()).save(out_dir / png_filename(name))
        env.close()
    if renderer is not None:
        renderer.close()


def main(argv: Sequence[str]) -> int:
    """Child-process entry: `python -m workers.envs.render OUT_DIR NAME...`."""
    out_dir, names = Path(argv[0]), list(argv[1:])
    try:
        import mujoco

        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception as e:  # any failure to get a GL context means "try the next backend"
        print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {e}", file=sys.stderr)
        return NO_GL_EXIT
    _render_all(out_dir, names)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
