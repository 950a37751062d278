"""scripts/import_official_data.py: the authors' per-episode files (official release, MTDiff SAC-Replay
layout `<root>/metaworld/<task>-v2/<i>.npz`) -> this project's `<task>-v3.npz`, read by the stages unchanged.

The source folders here are synthetic: random arrays of the right sizes, 12 episodes per task, so that
files 10 and 11 come after 9 only in numeric order (a lexicographic sort would put them after 1).
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import EPISODES, TINY, assert_one_error_line, describe, no_tmp_files, run_cli, run_stage, with_flag

import goskill_utils as gu

SOURCE_TASKS = ["push-v2", "reach-v2"]  # imported in this order (sorted folder names)
TASKS = ["push-v3", "reach-v3"]
N_EP = 12
T = gu.EPISODE_LEN


def source_episode(rng: np.random.Generator, task: str, i: int) -> dict:
    obs = rng.standard_normal((T + 1, gu.OBS_DIM)).astype(np.float32)
    ep = {
        "observations": obs[:-1],
        "next_observations": obs[1:],
        "actions": rng.uniform(-1, 1, (T, gu.ACT_DIM)).astype(np.float32),
        "rewards": (rng.uniform(0, 10, T) + 100 * i).astype(np.float32),  # returns tell the episodes apart
        "terminals": np.zeros(T, bool),
        "task": np.array(task),  # in the authors' files; not read
    }
    if task == "push-v2":  # the other storage the official code accepts: (T, 1) columns, float64, float flags
        ep["rewards"] = ep["rewards"].astype(np.float64)[:, None]
        ep["terminals"] = np.zeros((T, 1), np.float32)
    return ep


def write_official(root, n: int = N_EP) -> dict:
    """The authors' layout under `root` -> {task: [episode dicts]} (what was written)."""
    rng = np.random.default_rng(0)
    out = {}
    for task in SOURCE_TASKS:
        folder = root / "metaworld" / task
        folder.mkdir(parents=True)
        out[task] = [source_episode(rng, task, i) for i in range(n)]
        for i, ep in enumerate(out[task]):
            np.savez(folder / f"{i}.npz", **ep)
    out["reach-v2"][3]["actions"][7, 2] = 1.5  # outside [-1, 1]: MetaWorld clips it, so does the import
    np.savez(root / "metaworld" / "reach-v2" / "3.npz", **out["reach-v2"][3])
    (root / "metaworld" / "prompt").mkdir()  # the official prompt files: not read
    np.save(root / "metaworld" / "prompt" / "reach-v2-prompt-expert.npy", np.array([{"rewards": np.zeros(3)}]))
    return out


IMPORT_ARGS = ["--episodes", str(N_EP)]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    sources = write_official(root)
    out = root / "imported"
    proc = run_stage("scripts/import_official_data", ["--official-root", root, *IMPORT_ARGS, "--output-dir", out], root)
    return root, sources, out, proc


def test_import_matches_the_sources_in_file_index_order(imported):
    root, sources, out, proc = imported
    assert sorted(p.name for p in out.iterdir()) == [f"{t}.npz" for t in TASKS], describe(proc)
    data = gu.load_datasets(str(out), TASKS)  # the stages' own loader and its validation
    for task, src_task in zip(TASKS, SOURCE_TASKS):
        d, src = data[task], sources[src_task]
        assert d["observations"].shape == (N_EP, T + 1, gu.OBS_DIM)
        for i, ep in enumerate(src):  # episode i of the file is source file i.npz (10 after 9)
            np.testing.assert_array_equal(d["observations"][i, :T], ep["observations"])
            np.testing.assert_array_equal(d["observations"][i, 1:], ep["next_observations"])
            np.testing.assert_array_equal(d["actions"][i], np.clip(ep["actions"], -1, 1))
            np.testing.assert_array_equal(d["rewards"][i], ep["rewards"].reshape(T).astype(np.float32))
        returns = np.array([ep["rewards"].astype(np.float32).sum() for ep in src])
        np.testing.assert_allclose(d["rewards"].sum(1), returns, rtol=1e-6)
        assert np.all(np.diff(d["rewards"].sum(1)) > 0)  # numeric file order (returns grow with the index)
        assert not d["terminals"].any() and d["timeouts"][:, -1].all() and not d["timeouts"][:, :-1].any()
        assert not d["success"].any() and (d["goal_index"] == -1).all()
        assert np.isnan(d["rand_vec"]).all() and d["rand_vec"].shape[0] == N_EP
        np.testing.assert_array_equal(d["collection_order"], np.arange(N_EP))
        m = d["metadata"]
        assert m["format_version"] == gu.FORMAT_VERSION and m["task"] == task
        assert m["positions_stored"] is False and m["success_stored"] is False and m["benchmark_seed_known"] is False
        assert m["benchmark_seed"] == 0 and m["source"]["task"] == src_task and m["args"]["episodes"] == N_EP
    assert data["reach-v3"]["metadata"]["source"]["actions_clipped"] == 1
    assert data["reach-v3"]["actions"][3, 7, 2] == 1.0
    # Sub-Optimal: the first 50 % in collection order = source files 0..5
    sub = gu.load_task_dataset(str(out / "reach-v3.npz"), "sub-optimal")
    np.testing.assert_array_equal(sub["rewards"], data["reach-v3"]["rewards"][: N_EP // 2])
    no_tmp_files(out)


@pytest.mark.slow
def test_stages_train_on_it_and_replay_tools_refuse_it(imported, tmp_path):
    """The skill and policy stages train on the import unchanged; the tools that replay data episodes from
    their stored positions stop with one line naming the file and the field."""
    _, _, out, _ = imported
    skills = [*TINY, "--extract-iters", "4", "--enhance-iters", "0", "--log-every", "2"]
    for flag, value in (("--kmeans-init-step", "2"), ("--warmup-steps", "1"), ("--reseed-every", "0")):
        skills = with_flag(skills, flag, value)
    run_stage("extract_skills", [*skills, "--data-dir", out, "--output-dir", tmp_path / "sk"], tmp_path)
    ck = tmp_path / "sk" / "skills.pt"
    policy = ["--tasks", "reach,push", "--n-layers", "1", "--d-model", "32", "--n-heads", "2", "--context-len", "4",
              "--prompt-len", "2", "--warmup-steps", "1", "--iters", "4", "--batch-per-task", "4", "--no-cuda",
              "--policy", "go-skill", "--data-quality", "sub-optimal"]  # fmt: skip
    run_stage("train_policy", [*policy, "--skill-checkpoint", ck, "--data-dir", out, "--output-dir", tmp_path / "pol"],
              tmp_path)  # fmt: skip
    first = str(out / "reach-v3.npz")  # the checkpoints' first task (--tasks reach,push)
    atlas_args = ["--skill-checkpoint", ck, "--data-dir", out, "--output", tmp_path / "atlas.png"]
    atlas = run_cli("scripts/skill_atlas", atlas_args, tmp_path)
    assert_one_error_line(atlas, first, "'rand_vec'", "positions_stored")
    oracle_args = ["--skill-checkpoint", ck, "--policy-checkpoint", tmp_path / "pol" / "policy.pt",
                   "--data-dir", out, "--output-dir", tmp_path / "oracle"]  # fmt: skip
    oracle = run_cli("scripts/oracle_skills", oracle_args, tmp_path)
    assert_one_error_line(oracle, first, "'rand_vec'", "positions_stored")
    assert not (tmp_path / "atlas.png").exists() and not (tmp_path / "oracle" / "oracle_skills.json").exists()


def _drop(key):
    def edit(root):
        path = root / "metaworld" / "reach-v2" / "10.npz"
        with np.load(path) as f:
            ep = {k: f[k] for k in f.files if k != key}
        np.savez(path, **ep)
        return path

    return edit


def _replace(i, **arrays):
    def edit(root):
        path = root / "metaworld" / "reach-v2" / f"{i}.npz"
        with np.load(path) as f:
            ep = {k: f[k] for k in f.files}
        np.savez(path, **{**ep, **{k: v(ep[k]) for k, v in arrays.items()}})
        return path

    return edit


def _remove(i):
    def edit(root):
        path = root / "metaworld" / "reach-v2" / f"{i}.npz"
        path.unlink()
        return path

    return edit


def _jump(nxt):
    nxt = nxt.copy()
    nxt[41] += 1.0
    return nxt


# the bad file is in reach-v2, imported after push-v2: push-v3.npz must not be written either
BAD = {
    "missing-key": (_drop("rewards"), ["'rewards'", "missing"]),
    "short-episode": (
        _replace(9, **{k: (lambda a: a[:-1]) for k in ("observations", "next_observations", "actions", "rewards")}),
        ["'observations'", "500-step", "(499, 39)"],
    ),
    "wrong-obs-dim": (_replace(2, observations=lambda a: a[:, :38]), ["'observations'", "(500, 39)", "(500, 38)"]),
    "discontinuous": (_replace(4, next_observations=_jump), ["'next_observations'", "step 41"]),
    "non-finite": (_replace(1, rewards=lambda a: np.where(np.arange(T) == 7, np.nan, a)), ["'rewards'", "step 7"]),
    "missing-episode": (_remove(5), ["episode file missing", "0..11"]),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_and_writes_nothing(case, tmp_path):
    write_official(tmp_path, n=N_EP)
    edit, words = BAD[case]
    path = edit(tmp_path)
    out = tmp_path / "imported"
    proc = run_cli(
        "scripts/import_official_data", ["--official-root", tmp_path, *IMPORT_ARGS, "--output-dir", out], tmp_path,
    )  # fmt: skip
    assert_one_error_line(proc, str(path), *words)
    assert not out.exists() or not any(out.iterdir()), sorted(p.name for p in out.rglob("*"))


@pytest.mark.slow
def test_missing_task_folder_and_existing_output(tmp_path):
    write_official(tmp_path, n=EPISODES)
    out = tmp_path / "imported"
    args = ["--official-root", tmp_path, "--episodes", EPISODES, "--output-dir", out]
    proc = run_stage(  # the real command line
        "scripts/import_official_data", [*args, "--tasks", "reach-v2,window-open"], tmp_path, check=False
    )
    assert_one_error_line(proc, str(tmp_path / "metaworld" / "window-open-v2"), "task folder not found")
    assert not out.exists()
    run_stage("scripts/import_official_data", args, tmp_path)
    before = (out / "reach-v3.npz").read_bytes()
    again = run_cli("scripts/import_official_data", args, tmp_path)
    assert_one_error_line(again, str(out / "push-v3.npz"), "exists", "--overwrite")
    assert (out / "reach-v3.npz").read_bytes() == before
