"""evaluate.py --capture-video: the evaluated episodes rendered, labelled, and the numbers unchanged.

Rendering is headless: MUJOCO_GL=osmesa where libOSMesa is installed (CI installs libosmesa6), else EGL.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys

import pytest
from helpers import REPO, TIMEOUT, assert_one_error_line, describe, stage_cmd
from PIL import Image

GL = "osmesa" if ctypes.util.find_library("OSMesa") else "egl"
SIZE, EVERY = 48, 50


def evaluate(cwd, args, gl=GL) -> subprocess.CompletedProcess:
    cwd.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "MUJOCO_GL": gl}
    return subprocess.run(
        stage_cmd("evaluate", args), cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT
    )


@pytest.mark.slow
def test_capture_video_records_the_evaluated_episodes(skills_a, policies, tmp_path):
    common = ["--skill-checkpoint", skills_a.out / "skills.pt", "--policy-checkpoint", policies("go-skill").path,
              "--tasks", "reach-v3", "--episodes-per-task", "3", "--envs-per-task", "3", "--no-cuda"]  # fmt: skip
    plain = evaluate(tmp_path / "plain", [*common, "--output-dir", tmp_path / "plain" / "out"])
    assert plain.returncode == 0, describe(plain)
    video = evaluate(
        tmp_path / "video",
        [
            *common,
            "--capture-video",
            "--video-episodes",
            "2",
            "--video-size",
            SIZE,
            "--video-every",
            EVERY,
            "--output-dir",
            tmp_path / "video" / "out",
        ],  # fmt: skip
    )
    assert video.returncode == 0, describe(video)
    # the same episodes, success and returns with and without rendering
    a, b = (
        json.loads((tmp_path / r / "out" / "results.json").read_text())["tasks"]["reach-v3"] for r in ("plain", "video")
    )
    assert a["returns"] == b["returns"] and a["success"] == b["success"] and a["rand_vec"] == b["rand_vec"]

    folder = tmp_path / "video" / "out" / "videos"
    files = sorted(p.name for p in folder.iterdir())
    assert files[0].startswith("reach-v3__episode0.") and files[2].startswith("reach-v3__episode1.")
    assert files[1] == "reach-v3__episode0_strip.png" and len(files) == 4  # 2 episodes of 3 recorded
    video_file = folder / files[0]
    if video_file.suffix == ".gif":
        with Image.open(video_file) as gif:
            assert gif.n_frames == 500 // EVERY and gif.size == (SIZE, SIZE)
            frames = []
            for i in range(gif.n_frames):
                gif.seek(i)
                frames.append(gif.convert("RGB"))
        assert len({f.tobytes() for f in frames}) > 1  # the scene moves
    with Image.open(folder / "reach-v3__episode0_strip.png") as strip:
        assert strip.size == (8 * SIZE, SIZE)
        pixels = strip.convert("L").getextrema()
        assert pixels[1] - pixels[0] > 50  # a rendered scene, not a blank image


def test_capture_video_without_opengl_is_one_line(skills_a, policies, tmp_path):
    proc = evaluate(
        tmp_path,
        [
            "--skill-checkpoint",
            skills_a.out / "skills.pt",
            "--policy-checkpoint",
            policies("go-skill").path,
            "--tasks",
            "reach-v3",
            "--episodes-per-task",
            "1",
            "--no-cuda",
            "--capture-video",
            "--output-dir",
            tmp_path / "out",
        ],  # fmt: skip
        gl="no-such-backend",
    )
    assert_one_error_line(proc, "--capture-video", "MUJOCO_GL=no-such-backend", "libosmesa6")
    assert not (tmp_path / "out" / "results.json").exists()


@pytest.mark.slow
def test_skill_atlas_shows_every_skill_in_use(skills_a, dataset, tmp_path):
    """scripts/skill_atlas.py: one row per code that labels some window, with the same window counts as the
    skill model's own statistics (the same frozen labelling), three frames per example."""
    out = tmp_path / "atlas.png"
    proc = subprocess.run(
        stage_cmd("scripts/skill_atlas", ["--skill-checkpoint", skills_a.out / "skills.pt", "--data-dir", dataset,
                                          "--per-skill", "1", "--size", "32", "--output", out]),  # fmt: skip
        cwd=tmp_path, env={**os.environ, "MUJOCO_GL": GL}, capture_output=True, text=True, timeout=TIMEOUT,
    )  # fmt: skip
    assert proc.returncode == 0, describe(proc)
    stats = json.loads((skills_a.out / "skill_stats.json").read_text())
    rows = dict(line.split(":")[0].split()[1:2] + [line.split()[2]] for line in proc.stdout.splitlines()
                if line.startswith("skill "))  # fmt: skip
    assert rows == {k: str(n) for k, n in stats["windows_per_code"].items() if n > 0}
    with Image.open(out) as sheet:
        assert sheet.size[1] == len(rows) * (32 + 14)  # a row per skill: a 14-pixel caption band + frames
        assert sheet.size[0] == 90 + 1 * (3 * 32 + 4)


RENDER_IN_TURN = """
import goskill_env as genv
envs = []
for task in ("reach-v3", "window-open-v3"):
    env, goals = genv.make_task_env(task, 0, render_size=48)
    env.set_task(goals[0])
    env.reset()
    envs.append(env)
a1 = genv.render_frame(envs[0])
b = genv.render_frame(envs[1])
a2 = genv.render_frame(envs[0])
print("same", bool((a1 == a2).all()), "different", bool((a1 != b).any()))
"""


@pytest.mark.slow
def test_envs_rendering_in_turn_each_show_their_own_scene(tmp_path):
    """Two envs with their own GL contexts, rendered A, B, A: A's two frames agree (each env's context is made
    current before it renders; otherwise A's second frame is drawn in B's context). In a subprocess: MuJoCo
    picks its GL backend (MUJOCO_GL) when it is first imported."""
    env = {**os.environ, "MUJOCO_GL": GL, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", RENDER_IN_TURN], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=TIMEOUT)  # fmt: skip
    assert "same True different True" in proc.stdout, describe(proc)
