"""Stage 1 (collect_sac.py): the dataset files and their loader.

The collection runs are made as a user makes them: `python collect_sac.py ...` in a subprocess,
with tiny settings, data in a temporary folder and the working directory set to a temporary
folder (TensorBoard writes `runs/` there). The assertions are on what the runs wrote.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
from importlib.metadata import version
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import (
    TIMEOUT,
    assert_one_error_line,
    describe,
    load_script,
    run_cli,
    run_stage,
    save_proc,
    saved_proc,
    shared,
    stage_cmd,
    tb_events,
)  # TIMEOUT: seconds per subprocess

import collect_sac as cs
import goskill_env as genv
import goskill_utils as gu

SCRIPTED_TASKS = ["reach-v3", "push-v3"]
SCRIPTED_ARGS = [
    "--behavior",
    "scripted",
    "--tasks",
    "reach-v3,push",
    "--episodes-per-task",
    "3",
    "--random-episodes",
    "1",
]  # noise std per episode: uniform random, 1.0, 0.0

# SAC settings under which gradient updates happen (steps 300..1499), evaluations happen at steps
# 750 and 1500, checkpoints at 500 and 1000 (two data chunks), and a run stopped after 1200 steps
# resumes from the second checkpoint.
SAC_LEARNING_STARTS = 300
SAC_ARGS = [
    "--tasks",
    "reach",
    "--total-timesteps",
    "1500",
    "--learning-starts",
    str(SAC_LEARNING_STARTS),
    "--eval-every",
    "750",
    "--eval-episodes",
    "1",
    "--checkpoint-every",
    "500",
]
SAC_STOP_AFTER = 1200


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _cmd(args) -> list[str]:
    return stage_cmd("collect_sac", args)


def run_collect(args, cwd: Path) -> subprocess.CompletedProcess:
    return run_stage("collect_sac", args, cwd)


def raw_arrays(path) -> tuple[dict, dict]:
    """Every array of a dataset file as stored (no validation, no reordering) and its metadata."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "metadata"}
        meta = json.loads(str(z["metadata"]))
    return arrays, meta


def assert_same_arrays(a_path, b_path) -> None:
    a, _ = raw_arrays(a_path)
    b, _ = raw_arrays(b_path)
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), f"key {k!r} differs"


def replay(task: str, d: dict) -> None:
    """Re-run the recorded actions in a fresh env; the file must be what the env returns."""
    env, goals = genv.make_task_env(task, d["metadata"]["benchmark_seed"])
    assert len(goals) == gu.N_GOALS
    for ep in range(d["actions"].shape[0]):
        o = genv.replay_reset(env, goals, d["rand_vec"][ep])  # the episode's stored position
        obs, rew, term, trunc, succ = [o], [], [], [], []
        for t in range(gu.EPISODE_LEN):
            o, r, te, tr, info = env.step(d["actions"][ep, t])
            obs.append(o)
            rew.append(r)
            term.append(te)
            trunc.append(tr)
            succ.append(info["success"] > 0)
        obs = np.asarray(obs, np.float32)
        where = f"{task} episode {ep}"
        bad = np.flatnonzero(np.abs(obs - d["observations"][ep]).max(1) > 1e-5)
        np.testing.assert_allclose(
            obs,
            d["observations"][ep],
            rtol=0,
            atol=1e-5,
            err_msg=f"{where}: replayed observations differ from the file from step {bad[:1]} on",
        )
        np.testing.assert_allclose(
            np.asarray(rew, np.float32), d["rewards"][ep], rtol=1e-5, atol=1e-5, err_msg=f"{where}: rewards"
        )
        np.testing.assert_array_equal(np.asarray(succ), d["success"][ep], err_msg=f"{where}: success")
        np.testing.assert_array_equal(np.asarray(term), d["terminals"][ep], err_msg=f"{where}: terminals")
        np.testing.assert_array_equal(np.asarray(trunc), d["timeouts"][ep], err_msg=f"{where}: timeouts")


def assert_episode_structure(d: dict, n: int) -> None:
    assert d["observations"].shape == (n, gu.EPISODE_LEN + 1, 39)
    assert d["observations"].dtype == np.float32
    assert d["actions"].shape == (n, gu.EPISODE_LEN, 4)
    assert np.abs(d["actions"]).max() <= 1.0
    for k in ("rewards", "terminals", "timeouts", "success"):
        assert d[k].shape == (n, gu.EPISODE_LEN), k
    # MetaWorld never terminates; it truncates at step 500 and only there
    assert not d["terminals"].any()
    assert d["timeouts"][:, -1].all()
    assert not d["timeouts"][:, :-1].any()
    np.testing.assert_array_equal(d["collection_order"], np.arange(n))
    # goal-observable: the last 3 features are the goal, fixed within an episode
    goal = d["observations"][:, :, -3:]
    assert (goal == goal[:, :1]).all()
    assert np.abs(goal).sum(-1).min() > 0


# ----------------------------------------------------------------------------------------------
# fixtures: the collection runs, shared by the tests that read them
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def scripted(tmp_path_factory) -> SimpleNamespace:
    """Scripted collection of two tasks, 3 episodes each, over two worker processes."""
    args = [*SCRIPTED_ARGS, "--num-workers", "2"]
    build = lambda root: save_proc(root, run_collect([*args, "--data-dir", root / "data"], cwd=root / "cwd"))
    root = shared(tmp_path_factory, "scripted", args, build)
    data = root / "data"
    return SimpleNamespace(data=data, proc=saved_proc(root), paths={t: data / f"{t}.npz" for t in SCRIPTED_TASKS})


@pytest.fixture(scope="module")
def sac(tmp_path_factory) -> SimpleNamespace:
    """An uninterrupted tiny SAC run and, at the same time, one stopped after 700 steps."""
    root = tmp_path_factory.mktemp("sac")
    runs = {}
    for name, extra in (("full", []), ("part", ["--stop-after", SAC_STOP_AFTER])):
        cwd = root / name
        cwd.mkdir()
        out, err = open(cwd / "stdout.txt", "w"), open(cwd / "stderr.txt", "w")
        args = [*SAC_ARGS, *extra, "--data-dir", cwd / "data"]
        runs[name] = (
            cwd,
            args,
            subprocess.Popen(_cmd(args), cwd=cwd, stdout=out, stderr=err, stdin=subprocess.DEVNULL, text=True),
            out,
            err,
        )
    res = {}
    for name, (cwd, args, p, out, err) in runs.items():
        try:
            p.wait(timeout=TIMEOUT)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            out.close()
            err.close()
        res[name] = SimpleNamespace(
            cwd=cwd,
            data=cwd / "data",
            path=cwd / "data" / "reach-v3.npz",
            proc=subprocess.CompletedProcess(
                _cmd(args), p.returncode, (cwd / "stdout.txt").read_text(), (cwd / "stderr.txt").read_text()
            ),
        )
    return SimpleNamespace(**res)


# ----------------------------------------------------------------------------------------------
# 1. scripted collection: valid files that are what the environment did
# ----------------------------------------------------------------------------------------------
def test_scripted_files_valid(scripted):
    datasets = gu.load_datasets(str(scripted.data), SCRIPTED_TASKS)
    assert sorted(os.listdir(scripted.data)) == sorted([*(f"{t}.npz" for t in SCRIPTED_TASKS), "data_overview.png"])
    for task, d in datasets.items():
        assert_episode_structure(d, 3)
        np.testing.assert_array_equal(d["goal_index"], [-1, -1, -1])  # random-goal setting: no fixed goal
        np.testing.assert_array_equal(d["noise_std"], np.float32([-1.0, 1.0, 0.0]))  # -1 = uniform random
        assert d["rand_vec"].dtype == np.float64 and d["rand_vec"].shape[0] == 3
        assert len({tuple(v) for v in d["rand_vec"]}) == 3  # a fresh position every episode
        assert len({tuple(g) for g in d["observations"][:, 0, -3:]}) == 3  # three different goals
        if task == "reach-v3":  # the goal the agent sees is the stored position's goal (its last 3 floats)
            np.testing.assert_allclose(d["observations"][:, 0, -3:], d["rand_vec"][:, -3:], atol=1e-6)
        assert d["success"][-1].any(), f"{task}: the noise-free scripted expert failed"

        meta = d["metadata"]
        for key in ("format_version", "task", "benchmark_seed", "behavior", "args", "packages"):
            assert key in meta, key
        assert meta["format_version"] == gu.FORMAT_VERSION == 2
        assert meta["goals"] == "random" and meta["env_seed"] == genv.task_seed(1, task)
        assert meta["task"] == task
        assert meta["benchmark_seed"] == 0
        assert meta["behavior"] == "scripted"
        assert meta["args"]["episodes_per_task"] == 3 and meta["args"]["random_episodes"] == 1
        assert meta["args"]["tasks"] == "reach-v3,push"
        for pkg in ("numpy", "torch", "metaworld", "mujoco", "gymnasium"):
            assert meta["packages"][pkg] == version(pkg), pkg
        assert meta["packages"]["python"] == platform.python_version()

    out = scripted.proc.stdout
    assert "collected 2 task(s)" in out
    for task in SCRIPTED_TASKS:
        assert f"| {task} | near-optimal | 3 | 1500 |" in out
        assert f"| {task} | sub-optimal | 1 | 500 |" in out
        d = datasets[task]  # first vs last 20 episodes (here all 3): return and success
        ret, succ = d["rewards"].sum(1).mean(), d["success"].any(1).mean()
        assert f"| {task} | {ret:.0f} | {succ:.2f} | {ret:.0f} | {succ:.2f} |" in out


def test_scripted_writes_the_data_picture(scripted):
    import matplotlib.image

    png = scripted.data / "data_overview.png"
    assert f"wrote {png}" in scripted.proc.stdout
    img = matplotlib.image.imread(png)
    assert img.shape[0] > 150 and img.shape[1] > 300  # two panels side by side
    assert img[..., :3].std() > 0.05  # not a blank canvas


@pytest.mark.parametrize("task", [SCRIPTED_TASKS[0], pytest.param(SCRIPTED_TASKS[1], marks=pytest.mark.slow)])
def test_scripted_actions_replay(scripted, task):
    """Uniform-random, noisy and noise-free episodes all replay to the recorded data."""
    replay(task, gu.load_task_dataset(str(scripted.paths[task])))


def test_noise_schedule_linear_and_quadratic():
    """--noise-schedule against hand-computed stds: one random episode (inf), then u = 0, 1/3, 2/3, 1."""
    base = dict(episodes_per_task=5, random_episodes=1, noise_start=10.0, noise_end=1.0)
    linear = cs.noise_schedule(cs.Args(**base))
    quadratic = cs.noise_schedule(cs.Args(**base, noise_schedule="quadratic"))
    np.testing.assert_array_equal(linear, np.float32([np.inf, 10, 7, 4, 1]))  # 1 + 9 (1 - u)
    np.testing.assert_allclose(quadratic, [np.inf, 10, 5, 2, 1], rtol=1e-6)  # 1 + 9 (1 - u)^2: 9, 4, 1, 0
    assert linear.dtype == quadratic.dtype == np.float32


# ----------------------------------------------------------------------------------------------
# 2. SAC: gradient updates happen and are logged; the replay is the dataset
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sac_run_trains_and_logs(sac):
    full = sac.full
    assert full.proc.returncode == 0, describe(full.proc)
    d = gu.load_task_dataset(str(full.path))
    assert_episode_structure(d, 3)
    meta = d["metadata"]
    assert meta["behavior"] == "sac" and meta["task"] == "reach-v3"
    assert meta["args"]["total_timesteps"] == 1500 and meta["args"]["learning_starts"] == SAC_LEARNING_STARTS
    # the complete file supersedes the resume checkpoint
    assert not (full.data / "sac_checkpoints").exists()
    assert "step 1500: eval success" in full.proc.stdout
    assert "| reach-v3 | near-optimal | 3 | 1500 |" in full.proc.stdout

    run_dirs = sorted((full.cwd / "runs").iterdir())
    assert [p.name for p in run_dirs] == ["reach-v3__collect_sac__1"]
    qf = tb_events(run_dirs[0], "losses/qf_loss")
    assert len(qf) >= 3
    assert min(e.step for e in qf) >= SAC_LEARNING_STARTS
    assert all(np.isfinite(e.value) for e in qf)
    assert all(np.isfinite(e.value) for e in tb_events(run_dirs[0], "losses/actor_loss"))
    alpha = [e.value for e in tb_events(run_dirs[0], "losses/alpha")]
    assert alpha and all(a != 1.0 for a in alpha), f"entropy temperature never tuned: {alpha}"  # exp(0) = 1
    assert sorted(e.step for e in tb_events(run_dirs[0], "charts/eval_success_rate")) == [750, 1500]


@pytest.mark.slow
def test_sac_actions_replay(sac):
    """Both the random warm-up (steps < learning_starts) and the policy's actions replay."""
    assert sac.full.proc.returncode == 0, describe(sac.full.proc)
    replay("reach-v3", gu.load_task_dataset(str(sac.full.path)))


# ----------------------------------------------------------------------------------------------
# 3. SAC --stop-after + --resume = one uninterrupted run
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sac_stop_and_resume_is_bit_exact(sac):
    full, part = sac.full, sac.part
    assert full.proc.returncode == 0, describe(full.proc)
    line = assert_one_error_line(part.proc)
    assert f"stopped after {SAC_STOP_AFTER} steps" in line and "--resume" in line
    assert not part.path.exists()  # no complete file from a stopped run
    ck = part.data / "sac_checkpoints"
    # incremental checkpoints: each chunk holds only the episodes finished since the previous one
    assert sorted(p.name for p in ck.iterdir()) == [
        "reach-v3.chunk-0000000-0000001.npz",
        "reach-v3.chunk-0000001-0000002.npz",
        "reach-v3.pt",
    ]
    whole = gu.load_task_dataset(str(full.path))
    for i, name in enumerate(["reach-v3.chunk-0000000-0000001.npz", "reach-v3.chunk-0000001-0000002.npz"]):
        chunk = gu.load_task_dataset(str(ck / name))
        assert chunk["rewards"].shape[0] == 1 and chunk["metadata"]["first_episode"] == i
        np.testing.assert_array_equal(chunk["observations"][0], whole["observations"][i])
    # a kill between the chunk and the agent file leaves a chunk ahead of the agent: it is redone
    shutil.copy(ck / "reach-v3.chunk-0000001-0000002.npz", ck / "reach-v3.chunk-0000002-0000003.npz")

    resumed = run_collect([*SAC_ARGS, "--resume", "--data-dir", part.data], cwd=part.cwd)
    assert "resumed at step 1000" in resumed.stdout
    gu.load_task_dataset(str(part.path))
    assert_same_arrays(full.path, part.path)
    assert not ck.exists()


@pytest.mark.slow
def test_sac_shorter_run_is_the_first_episodes_of_the_longer_one(sac, tmp_path):
    """--total-timesteps only ends the loop: a run of half the steps holds, bit for bit, the first half of the
    longer run's episodes (its Sub-Optimal split), although their evaluations fall at other steps (docs/data.md)."""
    assert sac.full.proc.returncode == 0, describe(sac.full.proc)
    args = [a if a != "1500" else "1000" for a in SAC_ARGS]
    short = run_collect([*args, "--data-dir", tmp_path / "data"], cwd=tmp_path)
    assert short.returncode == 0, describe(short)
    assert "step 1000: eval success" in short.stdout and "step 750: eval success" in short.stdout
    (whole, _), (half, meta) = raw_arrays(sac.full.path), raw_arrays(tmp_path / "data/reach-v3.npz")
    assert sorted(half) == sorted(whole) and meta["args"]["total_timesteps"] == 1000
    for key in whole:
        assert half[key].shape[0] == 2 and whole[key].shape[0] == 3, key
        assert half[key].dtype == whole[key].dtype and np.array_equal(half[key], whole[key][:2]), f"key {key!r}"
    assert not np.array_equal(whole["actions"][1], whole["actions"][2])  # the episodes differ: not a vacuous match


# ----------------------------------------------------------------------------------------------
# 4. bad input: one line naming the problem, no traceback
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("spec, named", [("foo", "foo-v3"), ("reach,pushh-v3", "pushh-v3"), (",", "','")])
def test_unknown_task_is_one_error_line(tmp_path, spec, named):
    proc = run_cli(
        "collect_sac", ["--behavior", "scripted", "--tasks", spec, "--data-dir", tmp_path / "data"], tmp_path
    )
    line = assert_one_error_line(proc)
    assert "--tasks" in line and named in line
    assert "reach-v3" in line  # lists the valid names
    assert not (tmp_path / "data").exists()  # nothing written


def _rewrite(src: Path, dst: Path, meta_update=None, **changes) -> Path:
    arrays, meta = raw_arrays(src)
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v(arrays[k]) if callable(v) else v
    meta.update(meta_update or {})
    gu.save_npz_atomic(str(dst), arrays, meta)
    return dst


def _truncate(src: Path, dst: Path) -> Path:
    b = src.read_bytes()
    dst.write_bytes(b[: len(b) // 2])
    return dst


def _empty(src: Path, dst: Path) -> Path:
    dst.write_bytes(b"")
    return dst


def _flip_byte(src: Path, dst: Path) -> Path:
    b = bytearray(src.read_bytes())
    b[len(b) // 2] ^= 0xFF  # inside the (stored, uncompressed) observations array
    dst.write_bytes(bytes(b))
    return dst


def _nan_reward(r):
    r = r.copy()
    r[1, 7] = np.nan
    return r


CORRUPTIONS = {
    # name: (make the file from a valid one, strings the message must contain)
    "truncated": (_truncate, ["unreadable or truncated"]),
    "empty": (_empty, ["unreadable or truncated"]),
    "byte-flipped": (_flip_byte, ["unreadable"]),
    "missing": (lambda s, d: d, ["file not found"]),
    "obs-size-38": (
        lambda s, d: _rewrite(s, d, observations=lambda o: o[..., :38]),
        ["'observations'", "expected shape (3, 501, 39)", "found (3, 501, 38)"],
    ),
    "obs-float64": (
        lambda s, d: _rewrite(s, d, observations=lambda o: o.astype(np.float64)),
        ["'observations'", "float32", "float64"],
    ),
    "format-version": (
        lambda s, d: _rewrite(s, d, meta_update={"format_version": 3}),
        ["'metadata.format_version'", "expected 2", "found 3"],
    ),
    "old-format-version": (
        lambda s, d: _rewrite(s, d, meta_update={"format_version": 1}),
        ["'metadata.format_version'", "expected 2", "found 1", "re-collect"],
    ),
    "no-format-version": (
        lambda s, d: _rewrite(s, d, meta_update={"format_version": None}),
        ["'metadata.format_version'", "expected 2", "found None"],
    ),
    "missing-rand-vec": (lambda s, d: _rewrite(s, d, rand_vec=None), ["'rand_vec'", "missing"]),
    "rand-vec-float32": (
        lambda s, d: _rewrite(s, d, rand_vec=lambda v: v.astype(np.float32)),
        ["'rand_vec'", "float64", "float32"],
    ),
    "actions-out-of-range": (lambda s, d: _rewrite(s, d, actions=lambda a: a * 1.5), ["'actions'", "[-1, 1]"]),
    "nan-reward": (lambda s, d: _rewrite(s, d, rewards=_nan_reward), ["'rewards'", "finite"]),
    "missing-success": (lambda s, d: _rewrite(s, d, success=None), ["'success'", "missing"]),
    "short-actions": (
        lambda s, d: _rewrite(s, d, actions=lambda a: a[:2]),
        ["'actions'", "expected shape (3, 500, 4)", "found (2, 500, 4)"],
    ),
    "goal-index-50": (lambda s, d: _rewrite(s, d, goal_index=np.int64([0, 1, 50])), ["'goal_index'", "50"]),
    "no-episodes": (
        lambda s, d: _rewrite(s, d, **{k: (lambda v: v[:0]) for k in [*gu.SCHEMA, "noise_std"]}),
        ["at least one episode"],
    ),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_loader_rejects_bad_file(scripted, tmp_path, name):
    make, expected = CORRUPTIONS[name]
    path = make(scripted.paths["reach-v3"], tmp_path / "reach-v3.npz")
    with pytest.raises(gu.DatasetError) as e:
        gu.load_task_dataset(str(path))
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    for s in expected:
        assert s in msg, f"{s!r} not in {msg!r}"
    assert not cs.is_complete(str(path))  # so a re-run collects it again


def test_load_datasets_checks_task_and_benchmark_seed(scripted, tmp_path):
    src = scripted.paths["reach-v3"]
    shutil.copy(src, tmp_path / "push-v3.npz")  # a reach file under push's name
    with pytest.raises(gu.DatasetError, match=r"push-v3\.npz: key 'metadata\.task': expected push-v3, found reach-v3"):
        gu.load_datasets(str(tmp_path), ["push-v3"])
    shutil.copy(src, tmp_path / "reach-v3.npz")
    _rewrite(scripted.paths["push-v3"], tmp_path / "push-v3.npz", meta_update={"benchmark_seed": 7})
    with pytest.raises(gu.DatasetError, match=r"push-v3\.npz: key 'metadata\.benchmark_seed': expected 0 .*found 7"):
        gu.load_datasets(str(tmp_path), ["reach-v3", "push-v3"])
    with pytest.raises(gu.GoSkillError, match="data-quality"):
        gu.load_task_dataset(str(src), "half")


# ----------------------------------------------------------------------------------------------
# 5. a re-run skips complete files; --overwrite re-collects
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_rerun_skips_complete_files_and_overwrite_recollects(scripted, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(scripted.data, data)  # copy2: mtimes kept
    reach, push = data / "reach-v3.npz", data / "push-v3.npz"
    reach_bytes, reach_mtime = reach.read_bytes(), reach.stat().st_mtime_ns
    _truncate(scripted.paths["push-v3"], push)  # not complete: collected again

    proc = run_collect([*SCRIPTED_ARGS, "--data-dir", data], cwd=tmp_path / "cwd")
    assert "reach-v3: complete file exists, skipped" in proc.stdout, describe(proc)
    assert "push-v3: complete file exists" not in proc.stdout
    assert "collected 1 task(s)" in proc.stdout
    assert reach.read_bytes() == reach_bytes and reach.stat().st_mtime_ns == reach_mtime
    # re-collected in one process: the same data as the two-worker run (seeds are per task)
    assert_same_arrays(scripted.paths["push-v3"], push)

    proc = run_collect([*SCRIPTED_ARGS, "--tasks", "reach", "--overwrite", "--data-dir", data], cwd=tmp_path / "cwd")
    assert "skipped" not in proc.stdout and "collected 1 task(s)" in proc.stdout, describe(proc)
    assert reach.stat().st_mtime_ns != reach_mtime
    assert gu.read_metadata(str(reach))["args"]["overwrite"] is True
    assert_same_arrays(scripted.paths["reach-v3"], reach)
    assert sorted(os.listdir(data)) == ["data_overview.png", "push-v3.npz", "reach-v3.npz"]


def test_rerun_with_other_noise_settings_stops_instead_of_reusing(scripted, tmp_path):
    """A complete file made with another behaviour (here --noise-start) is neither reused nor replaced."""
    data = tmp_path / "data"
    shutil.copytree(scripted.data, data)
    before = (data / "reach-v3.npz").read_bytes()
    args = [*SCRIPTED_ARGS, "--tasks", "reach", "--noise-start", "3.0", "--data-dir", data]
    proc = run_cli("collect_sac", args, tmp_path / "cwd")
    assert proc.returncode != 0
    assert_one_error_line(proc, "reach-v3.npz", "other settings", "--noise-start", "--overwrite")
    assert (data / "reach-v3.npz").read_bytes() == before


# ----------------------------------------------------------------------------------------------
# 6. the sub-optimal split is the first half in collection order
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [6, 5, 1])
def test_sub_optimal_is_first_half_in_collection_order(tmp_path, n):
    d = gu.empty_episodes(n, 6)
    perm = np.random.default_rng(n).permutation(n)
    if n > 1:
        assert not np.array_equal(perm, np.arange(n))
    d["collection_order"] = perm.astype(np.int64)  # stored episode i was collected perm[i]-th
    ids = np.arange(n)  # mark every key with the stored index
    d["observations"][:] = ids[:, None, None]
    d["actions"][:] = (ids / 10)[:, None, None]
    d["rewards"][:] = ids[:, None]
    d["success"][:] = (ids % 2 == 1)[:, None]
    d["timeouts"][:, -1] = True
    d["goal_index"][:] = ids
    d["rand_vec"][:] = ids[:, None]
    d["noise_std"] = ids.astype(np.float32)
    path = tmp_path / "reach-v3.npz"
    gu.save_npz_atomic(str(path), d, cs.make_metadata("reach-v3", cs.Args()))

    by_order = np.argsort(perm)  # stored index of the episode collected 0th, 1st, ...
    near = gu.load_task_dataset(str(path), "near-optimal")
    sub = gu.load_task_dataset(str(path), "sub-optimal")
    half = max(1, n // 2)
    np.testing.assert_array_equal(near["collection_order"], np.arange(n))
    np.testing.assert_array_equal(sub["collection_order"], np.arange(half))
    for out, idx in ((near, by_order), (sub, by_order[:half])):
        for k in [*gu.SCHEMA, "noise_std"]:
            np.testing.assert_array_equal(out[k], d[k][idx], err_msg=k)
    assert sub["rewards"].size == half * gu.EPISODE_LEN
    assert sub["metadata"]["task"] == "reach-v3"


# ----------------------------------------------------------------------------------------------
# 7. atomic write
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("exc", [OSError("No space left on device"), KeyboardInterrupt()])
def test_save_npz_atomic_keeps_previous_file(tmp_path, monkeypatch, exc):
    arrays = gu.empty_episodes(1, 6)
    meta = cs.make_metadata("reach-v3", cs.Args())
    path = tmp_path / "sub" / "reach-v3.npz"
    gu.save_npz_atomic(str(path), arrays, meta)  # creates the folder, writes exactly `path`
    assert os.listdir(path.parent) == ["reach-v3.npz"]
    before = path.read_bytes()

    real_savez = np.savez

    def savez_then_fail(f, *a, **k):
        real_savez(f, *a, **k)  # the whole archive is written ...
        f.write(b"garbage")
        raise exc  # ... and then the write fails (disk full, kill)

    monkeypatch.setattr(cs.np, "savez", savez_then_fail)
    expected = gu.GoSkillError if isinstance(exc, OSError) else type(exc)  # an OS error becomes one line
    with pytest.raises(expected) as e:
        gu.save_npz_atomic(str(path), gu.empty_episodes(2, 6), meta)
    if expected is gu.GoSkillError:
        assert str(e.value).startswith(f"{path}: could not write (") and "\n" not in str(e.value)
    with pytest.raises(expected):
        gu.save_npz_atomic(str(tmp_path / "sub" / "push-v3.npz"), arrays, meta)
    monkeypatch.undo()

    assert os.listdir(path.parent) == ["reach-v3.npz"]  # no .tmp, no half-written push file
    assert path.read_bytes() == before
    assert gu.load_task_dataset(str(path))["rewards"].shape == (1, gu.EPISODE_LEN)


# ----------------------------------------------------------------------------------------------
# 8. task sets
# ----------------------------------------------------------------------------------------------
def test_resolve_tasks_sets():
    import metaworld.env_dict as ed
    from metaworld.policies import ENV_POLICY_MAP

    sets = {name: genv.resolve_tasks(name) for name in ("mt10", "mt30", "mt50", "ml45-train", "ml45-test")}
    assert {k: len(v) for k, v in sets.items()} == {
        "mt10": 10,
        "mt30": 30,
        "mt50": 50,
        "ml45-train": 45,
        "ml45-test": 5,
    }
    for name, tasks in sets.items():
        assert len(set(tasks)) == len(tasks), name
        assert set(tasks) <= set(sets["mt50"]), name
    assert set(sets["mt50"]) == set(ed.ALL_V3_ENVIRONMENTS) <= set(ENV_POLICY_MAP)  # every task has an expert
    assert sets["mt10"] == list(ed.MT10_V3)
    assert (
        set(sets["ml45-test"])
        == set(ed.ML45_V3["test"])
        == {"bin-picking-v3", "box-close-v3", "door-lock-v3", "door-unlock-v3", "hand-insert-v3"}
    )
    assert set(sets["ml45-train"]) == set(ed.ML45_V3["train"])
    assert not set(sets["ml45-train"]) & set(sets["ml45-test"])
    assert set(sets["ml45-train"]) | set(sets["ml45-test"]) == set(sets["mt50"])
    assert genv.resolve_tasks("MT10") == sets["mt10"]


def test_resolve_tasks_names():
    assert genv.resolve_tasks("reach") == ["reach-v3"]
    assert genv.resolve_tasks(" reach-v3 , push,pick-place ") == ["reach-v3", "push-v3", "pick-place-v3"]
    assert genv.resolve_tasks("push,reach,push-v3") == ["push-v3", "reach-v3"]  # order kept, duplicates dropped
    for bad in ("foo", "reach,foo", "", " , ", "reach-v2"):
        with pytest.raises(gu.GoSkillError, match="unknown task"):
            genv.resolve_tasks(bad)


# ----------------------------------------------------------------------------------------------
# 9. the random-goal setting (paper appendix A) and MetaWorld's fixed goals as an option
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_fixed_goals_option_uses_the_pre_sampled_goals(tmp_path):
    run_collect(
        [
            "--behavior",
            "scripted",
            "--tasks",
            "reach",
            "--episodes-per-task",
            "2",
            "--goals",
            "fixed",
            "--data-dir",
            tmp_path / "data",
        ],
        cwd=tmp_path,
    )
    d = gu.load_task_dataset(str(tmp_path / "data" / "reach-v3.npz"))
    np.testing.assert_array_equal(d["goal_index"], [0, 1])
    _, goals = genv.make_task_env("reach-v3", 0)
    import pickle

    for ep in range(2):  # each episode on goal ep's stored position
        np.testing.assert_array_equal(d["rand_vec"][ep], pickle.loads(goals[ep].data)["rand_vec"])
    assert d["metadata"]["goals"] == "fixed"
    replay("reach-v3", d)


def test_goal_sampler_random_positions_are_fresh_and_seeded():
    env, goals = genv.make_task_env("push-v3", 0)
    stored = {tuple(__import__("pickle").loads(g.data)["rand_vec"]) for g in goals}
    a = genv.GoalSampler(env, goals, "random", 123)
    first = [a.reset()[1] for _ in range(5)]
    assert len({tuple(v) for v in first}) == 5  # a new position at every reset
    assert not {tuple(v) for v in first} & stored  # none of MetaWorld's 50 pre-sampled goals
    env2, _ = genv.make_task_env("push-v3", 0)
    b = genv.GoalSampler(env2, goals, "random", 123)
    np.testing.assert_array_equal(np.stack(first), np.stack([b.reset()[1] for _ in range(5)]))  # seeded
    assert genv.task_seed(1, "push-v3") != genv.task_seed(1, "push-v3", "eval")  # data and eval streams differ


def test_old_format_file_stops_a_stage_with_one_line(scripted, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for task in SCRIPTED_TASKS:
        _rewrite(scripted.paths[task], data / f"{task}.npz", meta_update={"format_version": 1})
    proc = run_cli(
        "extract_skills",
        ["--tasks", "reach,push", "--data-dir", data, "--output-dir", tmp_path / "out", "--no-cuda"],
        tmp_path,
    )
    line = assert_one_error_line(proc)
    assert "reach-v3.npz" in line and "format_version" in line and "re-collect" in line
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_data_quality_measures_splits_tail_and_progression():
    """scripts/data_quality.py's per-task numbers on a hand-made task of 10 episodes in collection order."""
    dq = load_script("data_quality")
    returns = np.array([0.0, 2.0, 1.0, 3.0, 5.0, 4.0, 7.0, 6.0, 9.0, 10.0])  # fifths: 1, 2, 4.5, 6.5, 9.5
    rewards = np.zeros((10, 500))
    rewards[:, 0] = returns
    success = np.zeros((10, 500), bool)
    success[[3, 7, 8, 9], 100] = True  # one success in the first half (episode 3), three in the last four
    r = dq.task_quality({"rewards": rewards, "success": success, "metadata": {}})
    assert r["episodes"] == 10 and r["near_optimal_success"] == pytest.approx(0.4)
    assert r["sub_optimal_success"] == pytest.approx(0.2)  # 1 of the first 5
    assert r["tail_episodes"] == 2 and r["tail_successes"] == 2
    assert r["return_fifths"] == pytest.approx([1.0, 2.0, 4.5, 6.5, 9.5]) and r["rises"]
    # the weakest step: fifths 1 -> 2 (episodes [0, 2] -> [1, 3]): diff 1 over sqrt(2/2 + 2/2) = 0.707
    assert r["weakest_step_se"] == pytest.approx(1 / np.sqrt(2.0))
    rewards[4, 0], rewards[5, 0] = 0.0, 0.0  # third fifth drops to 0: no longer rising
    assert not dq.task_quality({"rewards": rewards, "success": success, "metadata": {}})["rises"]
