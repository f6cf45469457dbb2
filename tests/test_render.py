"""esac-render on one tiny CLI run (shared by every test here): errors for bad run dirs, the Brax
HTML fallback when GL cannot work, the video when it can, and the mp4/GIF writers.

Rendering runs in subprocesses: MUJOCO_GL is read once when mujoco is first imported, and this
pytest process has imported it already (training imports brax)."""
from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
import zlib

import numpy as np
import pytest

from esac_mjx import render

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LENGTH = 8


@pytest.fixture(scope="module")
def run(tiny_run):
    return tiny_run  # its episodes are LENGTH steps long


def _render(args: list[str], cwd, **env_changes: str | None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")])}
    for k, v in env_changes.items():
        env.pop(k, None) if v is None else env.__setitem__(k, v)
    # cwd: a scratch dir, as MuJoCo writes MUJOCO_LOG.TXT into the cwd on warnings and errors.
    return subprocess.run([sys.executable, "-m", "esac_mjx.render", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_bad_run_dirs_fail_clearly(run, tmp_path, capsys):
    # esac-train rendered its own rollout into the run; a refused call must add or touch nothing
    before = {p: p.stat().st_mtime_ns for p in run.glob("rollout.*")}
    assert render.main([str(tmp_path / "missing")]) == 2
    assert "no readable config.json" in capsys.readouterr().err
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.json").write_text((run / "config.json").read_text())
    assert render.main([str(bare)]) == 2
    assert "no checkpoint under" in capsys.readouterr().err
    assert render.main([str(run), "--seed-index", "4"]) == 2
    assert "out of range: the run has 4 seed(s)" in capsys.readouterr().err
    assert render.main([str(run), "--step", "7"]) == 2
    assert "no checkpoint step 7; kept: [1, 2]" in capsys.readouterr().err
    assert not list(tmp_path.rglob("rollout.*"))
    assert {p: p.stat().st_mtime_ns for p in run.glob("rollout.*")} == before


def test_no_gl_writes_brax_html(run, tmp_path):
    # GLFW needs a display: with none, mujoco.Renderer raises (here and on any headless CI).
    out = tmp_path / "vid" / "ep.mp4"
    res = _render([str(run), "--out", str(out)], tmp_path, MUJOCO_GL="glfw", DISPLAY=None,
                  WAYLAND_DISPLAY=None)
    assert res.returncode == 0, res.stderr[-2000:]
    line = res.stdout.strip().splitlines()[-1]
    assert (line.startswith("[esac-render] GL unavailable (MUJOCO_GL='glfw': ")
            and "Error" in line), line
    html = out.with_suffix(".html")
    assert "wrote the Brax HTML viewer of point_mass_jax / quick" in line and str(html) in line
    assert not out.exists()
    text = html.read_text()
    assert 'id="brax-viewer"' in text and "new Viewer(" in text
    system = json.loads(zlib.decompress(base64.b64decode(
        re.search(r'var system = "([^"]+)"', text)[1])))
    assert len(system["states"]["x"]) == LENGTH  # one viewer state per env step


def _gl_backend() -> str | None:
    for backend in ("egl", "osmesa"):
        if render.probe_gl(backend) is None:
            return backend
    return None


def test_video_with_gl(run, tmp_path):
    backend = _gl_backend()
    if backend is None:
        pytest.skip("no headless GL here (neither MUJOCO_GL=egl nor osmesa can make a context)")
    out = tmp_path / "ep.mp4"
    res = _render([str(run), "--out", str(out), "--width", "64", "--height", "48"], tmp_path,
                  MUJOCO_GL=None)
    assert res.returncode == 0, res.stderr[-2000:]
    line = res.stdout.strip().splitlines()[-1]
    m = re.search(rf"{LENGTH} frames at 10 fps \(MUJOCO_GL=(\w+)\) -> (\S+)", line)
    assert m and m[1] == backend, line  # MUJOCO_GL unset: egl tried first, then osmesa
    assert _frame_count(m[2]) == LENGTH


def _frame_count(path: str) -> int:
    if path.endswith(".gif"):
        from PIL import Image
        with Image.open(path) as im:
            return im.n_frames
    assert path.endswith(".mp4") and open(path, "rb").read(12)[4:8] == b"ftyp", path
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="to count the mp4's frames")
    return imageio_ffmpeg.count_frames_and_secs(path)[0]


def _frames(t: int = 5) -> np.ndarray:
    # Distinct frames: Pillow would merge identical consecutive GIF frames.
    return (np.arange(t, dtype=np.uint8)[:, None, None, None] * 40
            + np.zeros((t, 16, 24, 3), np.uint8))


def test_gif_when_no_mp4_encoder(tmp_path, monkeypatch):
    monkeypatch.setattr(render, "_ffmpeg_exe", lambda: None)
    path, note = render.write_frames(_frames(), str(tmp_path / "a.mp4"), fps=10.0)
    assert path == str(tmp_path / "a.gif") and "no mp4 encoder" in note and "GIF" in note
    assert not (tmp_path / "a.mp4").exists() and _frame_count(path) == 5
    from PIL import Image, ImageSequence
    with Image.open(path) as im:
        assert [f.info["duration"] for f in ImageSequence.Iterator(im)] == [100] * 5


def test_mp4_when_ffmpeg_exists(tmp_path):
    if render._ffmpeg_exe() is None:
        pytest.skip("no ffmpeg here (install the 'render' extra: imageio-ffmpeg)")
    path, note = render.write_frames(_frames(), str(tmp_path / "a.mp4"), fps=10.0)
    assert (path, note) == (str(tmp_path / "a.mp4"), "") and _frame_count(path) == 5
