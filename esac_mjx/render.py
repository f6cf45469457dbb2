"""`esac-render RUN_DIR`: one episode of a run's saved policy (deterministic rule) to a video with
MuJoCo's offscreen renderer, or to Brax's HTML viewer when no OpenGL context can be had.

MuJoCo picks its GL backend from MUJOCO_GL once, when `mujoco` is first imported (brax imports it),
and a broken backend can make that import itself fail (MUJOCO_GL=osmesa without libOSMesa does).
So `main` probes backends in throwaway subprocesses first and sets os.environ["MUJOCO_GL"] before
anything here imports mujoco; a caller that already imported mujoco gets whatever it loaded."""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

_PROBE = ("import mujoco; r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8); "
          "r.close()")


def probe_gl(backend: str, timeout: float = 60.0) -> str | None:
    """None if a mujoco.Renderer can be made with MUJOCO_GL=backend, else the error's last line."""
    import tempfile
    env = {**os.environ, "MUJOCO_GL": backend}
    try:  # in a scratch cwd: MuJoCo's fatal errors also write MUJOCO_LOG.TXT into the cwd
        with tempfile.TemporaryDirectory() as cwd:
            p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                               text=True, timeout=timeout, cwd=cwd)
    except subprocess.TimeoutExpired:
        return f"timed out after {timeout:.0f} s"
    lines = [l for l in p.stderr.splitlines() if l.strip()]
    return None if p.returncode == 0 else (lines[-1] if lines else f"exit code {p.returncode}")


def choose_gl() -> tuple[str | None, str]:
    """(backend that works, "") or (None, why none does). A user-set MUJOCO_GL is the only one
    tried; unset, "egl" (GPU or Mesa) then "osmesa" (software). The winner is put in
    os.environ."""
    if "mujoco" in sys.modules:  # too late to choose: try what this process has loaded
        return os.environ.get("MUJOCO_GL", ""), ""
    user = os.environ.get("MUJOCO_GL")
    errors = []
    for backend in [user] if user is not None else ["egl", "osmesa"]:
        err = probe_gl(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            return backend, ""
        errors.append(f"MUJOCO_GL={backend!r}: {err}")
    os.environ["MUJOCO_GL"] = "disable"  # so importing mujoco (for the HTML fallback) cannot fail
    return None, "; ".join(errors)


def rollout(run_dir: str, seed_index: int = 0, episode_length: int | None = None, key: int = 0,
            env: Any = None, step: int | None = None) -> list[Any]:
    """Pipeline states (on host) after each step of one episode of the saved deterministic policy
    on one env, loaded as esac-eval loads it. Stops at the first `done` or after episode_length
    steps."""
    import jax

    from esac_mjx.checkpoint import check_run_dir, load_policy
    from esac_mjx.envs import make_env

    cli, _ = check_run_dir(run_dir, seed_index)
    policy = load_policy(os.path.join(run_dir, "checkpoints"), step=step, seed_index=seed_index)
    env = env if env is not None else make_env(cli["env"])
    reset = jax.jit(env.reset)
    # One compiled function for policy + env step: a Python loop of dispatches, one compile.
    act_step = jax.jit(lambda st, k: env.step(st, policy(st.obs, k)))
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(key))
    st, states = reset(k_reset), []
    for k in jax.random.split(k_run, episode_length or cli["episode_length"]):
        st = act_step(st, k)
        states.append(jax.device_get(st.pipeline_state))
        if float(st.done) > 0:
            break
    return states


def _set(model: Any, data: Any, s: Any) -> None:
    import mujoco
    data.qpos[:], data.qvel[:] = np.asarray(s.q), np.asarray(s.qd)
    mujoco.mj_forward(model, data)  # positions of every body and geom from q


def render_frames(env: Any, states: list[Any], width: int = 480, height: int = 360,
                  camera: str | int | None = None) -> np.ndarray:
    """(T, height, width, 3) uint8 frames. Raises whatever MuJoCo raises when there is no GL."""
    import mujoco

    model = env.sys.mj_model
    # The offscreen buffer (640x480 by default) caps the image size; grow it rather than refuse.
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    cam: Any = camera
    if camera is None:  # a fixed free camera framing the origin and every body over the episode
        pos = [np.zeros((1, 3))]
        for s in states:  # geoms, not just body origins: a pendulum's pole hangs off its hinge
            _set(model, data, s)
            pos += [data.xpos[1:].copy(), data.geom_xpos[model.geom_bodyid > 0]]
        pos = np.concatenate(pos)
        lo, hi = pos.min(0), pos.max(0)
        cam = mujoco.MjvCamera()
        cam.lookat[:] = (lo + hi) / 2
        cam.distance = 1.3 * (np.linalg.norm(hi - lo) + 2 * model.stat.extent)
        # Motion in the xy plane only (point_mass) reads best from above; else a side view along y
        # (the sagittal plane of the Brax walkers, cheetah and pendulums).
        span = hi - lo
        cam.elevation = -89.0 if span[2] < 0.1 * max(span[0], span[1], 1e-9) else -20.0
        cam.azimuth = 90.0
    if model.nlight == 0:  # only the dim default headlight would light the scene
        model.vis.headlight.ambient[:], model.vis.headlight.diffuse[:] = 0.4, 0.8
    opt = mujoco.MjvOption()
    opt.frame = mujoco.mjtFrame.mjFRAME_WORLD  # world axes mark the origin (point_mass's goal)
    renderer = mujoco.Renderer(model, height, width)
    try:
        frames = []
        for s in states:
            _set(model, data, s)
            renderer.update_scene(data, camera=cam, scene_option=opt)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()  # explicitly: EGL's teardown in __del__ at exit prints spurious errors
    return np.stack(frames)


def _ffmpeg_exe() -> str | None:
    try:  # the `render` extra (imageio-ffmpeg) ships its own ffmpeg binary
        import imageio_ffmpeg
        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return shutil.which("ffmpeg")


def write_frames(frames: np.ndarray, out_path: str, fps: float) -> tuple[str, str]:
    """(path written, note). H.264 mp4 through ffmpeg when there is one; else an animated GIF next
    to out_path (Pillow comes with matplotlib), and the note says so."""
    _, h, w, _ = frames.shape
    exe = _ffmpeg_exe()
    if exe:
        p = subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                            "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-", "-an", "-vcodec",
                            "libx264", "-pix_fmt", "yuv420p", out_path],
                           input=frames.tobytes(), capture_output=True)
        if p.returncode == 0:
            return out_path, ""
        why = f"ffmpeg failed: {p.stderr.decode(errors='replace').strip()[-300:]}"
    else:
        why = "no mp4 encoder (pip install 'esac-mjx[render]' or put ffmpeg on PATH)"
    from PIL import Image
    gif = os.path.splitext(out_path)[0] + ".gif"
    images = [Image.fromarray(f) for f in frames]
    # Pillow merges identical consecutive frames into one longer frame; total duration is kept.
    images[0].save(gif, save_all=True, append_images=images[1:], duration=round(1000.0 / fps),
                   loop=0)
    return gif, f"{why}; wrote an animated GIF instead"


def real_time_fps(env: Any) -> float:
    """1 / env.dt, rounded: dt is float32 (0.1 -> 9.9999998 fps otherwise)."""
    return round(1.0 / float(env.dt), 4)


def render_video(env: Any, states: list[Any], out_path: str, width: int = 480, height: int = 360,
                 fps: float | None = None, camera: str | int | None = None) -> tuple[str, str]:
    """Render `states` and write them at fps (default real time, 1 / env.dt) -> (path, note)."""
    frames = render_frames(env, states, width, height, camera)
    return write_frames(frames, out_path, fps or real_time_fps(env))


def html_fallback(env: Any, states: list[Any], out_path: str) -> str:
    """Brax's HTML viewer of the episode, written next to out_path with an .html suffix."""
    from brax.io import html
    if not hasattr(states[0], "x"):  # joints only (point_mass_jax): MJX gives the body poses
        import jax
        from brax.mjx import pipeline
        poses = jax.jit(pipeline.init)
        states = [poses(env.sys, s.q, s.qd) for s in states]
    path = os.path.splitext(out_path)[0] + ".html"
    with open(path, "w") as fh:
        fh.write(html.render(env.sys, states))
    return path


def build_parser() -> argparse.ArgumentParser:
    from esac_mjx import cli_flags
    p = argparse.ArgumentParser(
        prog="esac-render", formatter_class=cli_flags.HelpFormatter,
        description="Render one episode of a run's saved policy (deterministic rule) to a video; "
                    "headless with MUJOCO_GL=egl or osmesa (unset: tries egl, then osmesa). "
                    "Without GL it writes Brax's HTML viewer instead.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="an esac-train run directory")
    p.add_argument("--out", default=None, help="video path (default RUN_DIR/rollout.mp4)")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (0-based)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (epoch); default latest")
    p.add_argument("--episode-length", type=int, default=None, help="default: the run's")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the episode")
    p.add_argument("--width", type=int, default=480,
                   help="pixels (rounded down to even for H.264)")
    p.add_argument("--height", type=int, default=360,
                   help="pixels (rounded down to even for H.264)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from esac_mjx.checkpoint import check_run_dir  # imports no mujoco: GL is still unchosen
        cli, steps = check_run_dir(args.run_dir, args.seed_index, args.step)
        width, height = args.width - args.width % 2, args.height - args.height % 2
        if width < 2 or height < 2 or (args.episode_length is not None and args.episode_length < 1):
            raise ValueError("--width/--height must be >= 2 and --episode-length >= 1")
    except ValueError as e:
        print(f"esac-render: error: {e}", file=sys.stderr)
        return 2
    out = args.out or os.path.join(args.run_dir, "rollout.mp4")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    backend, gl_error = choose_gl()  # before the first import of mujoco below
    from esac_mjx.envs import make_env

    env = make_env(cli["env"])
    states = rollout(args.run_dir, args.seed_index, args.episode_length, args.seed, env=env,
                     step=args.step)
    what = (f"{cli['env']} / {cli['preset']}, seed {cli['seed'] + args.seed_index} (index "
            f"{args.seed_index}), checkpoint {args.step if args.step is not None else steps[-1]}")
    if backend is not None:
        try:
            frames = render_frames(env, states, width, height)
        except Exception as e:  # no context (EGL/OSMesa/GLFW) or a failed GL call: fall back below
            first = (str(e).strip().splitlines() or [""])[0]
            gl_error = f"MUJOCO_GL={backend!r}: {type(e).__name__}: {first}"
        else:
            fps = real_time_fps(env)
            path, note = write_frames(frames, out, fps)
            print(f"[esac-render] {what}: {len(frames)} frames at {fps:g} fps "
                  f"(MUJOCO_GL={backend}) -> {os.path.abspath(path)}"
                  + (f" ({note})" if note else ""), flush=True)
            return 0
    path = html_fallback(env, states, out)
    print(f"[esac-render] GL unavailable ({gl_error}); wrote the Brax HTML viewer of {what} "
          f"({len(states)} steps) to {os.path.abspath(path)} instead", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
