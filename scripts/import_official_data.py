"""Import the paper's dataset: the authors' per-episode files -> this project's `<task>.npz` files.

The official release (DarkDawn233/GoSkill) trains on the MTDiff SAC-Replay data its README links to,
laid out one file per episode:

    <root>/metaworld/<task>-v2/<i>.npz     i = 0, 1, 2, ... in collection order
        observations (500, 39), actions (500, 4), rewards (500,), next_observations (500, 39),
        terminals (500,)  (rewards / terminals may also be (500, 1), terminals may be named `dones` as the
        official batch code allows; other keys, e.g. `task`, are ignored)
    <root>/metaworld/prompt/<task>-v2-prompt-<mode>.npy   (not read: train_policy.py picks its own prompts)

The official loader reads episodes 0..1999 of a task folder for `expert` (Near-Optimal) and 0..999 of the
same folder for `medium` (Sub-Optimal). This script writes `<output-dir>/<task>-v3.npz` per task in the
schema of collect_sac.py (docs/data.md), episodes in the numeric order of the file index, so every stage
trains on it unchanged; `--data-quality sub-optimal` (the first 50 % in collection order) of an `expert`
import is exactly the official `medium` set.

What the authors' files do not hold is marked in each file's metadata, not invented:
- `positions_stored: false`: no reset position per episode; `rand_vec` is NaN, and the tools that replay
  episodes from their positions (scripts/skill_atlas.py, scripts/oracle_skills.py) refuse the file;
- `success_stored: false`: no `info["success"]`; `success` is all False (training does not read it);
- `benchmark_seed_known: false`: the seed of the authors' benchmark goals is not recorded;
  `benchmark_seed` is --benchmark-seed (the seed the later stages build MetaWorld benchmarks with).
Actions are clipped to [-1, 1] (MetaWorld executes the clipped action; the count is in the metadata).
Episodes that are not 500 steps, missing keys, wrong shapes, non-finite values or a missing episode file
stop the import with one line naming the file and the key; nothing is written then (the files are staged
in a temporary folder and moved into --output-dir only after every task has been read).

Run:  python scripts/import_official_data.py --official-root /path/to/data --output-dir data/official
      python train_policy.py --data-dir data/official ...   (any stage, --tasks as imported)
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import zipfile
from dataclasses import asdict, dataclass
from typing import Literal

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from goskill_env import TASK_SETS, make_task_env, resolve_tasks  # noqa: E402
from goskill_utils import (  # noqa: E402
    ACT_DIM,
    EPISODE_LEN,
    FORMAT_VERSION,
    OBS_DIM,
    DatasetError,
    GoSkillError,
    cli,
    empty_episodes,
    ensure_writable,
    load_task_dataset,
    package_versions,
    progress,
    require_counts,
    save_npz_atomic,
)

MODE_EPISODES = {"expert": 2000, "medium": 1000}  # episodes 0..n-1 of a task folder, as the official loader reads
SOURCE = "official GO-Skill release / MTDiff SAC-Replay, one .npz per episode"


@dataclass
class Args:
    official_root: str
    """the authors' data root: the folder holding `metaworld/<task>-v2/<i>.npz` (their `data_save_path`),
    or that `metaworld/` folder itself"""
    mode: Literal["expert", "medium"] = "expert"
    """the official split to import: expert (Near-Optimal: episodes 0..1999 of each task folder) or medium
    (Sub-Optimal: episodes 0..999 of the same folder). An expert import serves both: the stages'
    `--data-quality sub-optimal` takes its first 50 %, which is the medium set"""
    episodes: int | None = None
    """episodes per task, the first N by file index (default: the mode's 2000 or 1000); files 0..N-1 must exist"""
    tasks: str | None = None
    """comma list of tasks, v2 or v3 names (`reach-v2`, `reach-v3`, `reach`) or a set (mt10, mt30, mt50,
    ml45-train, ml45-test); default: every `<task>-v2` folder under the root"""
    output_dir: str = "data"
    """folder for the imported `<task>-v3.npz` files (the --data-dir of the later stages)"""
    benchmark_seed: int = 0
    """written as the files' `benchmark_seed` (unknown for the authors' data, marked so): the seed the later
    stages build each task's MetaWorld benchmark with (evaluate.py's goals); 0 as collect_sac.py's default"""
    overwrite: bool = False
    """replace existing `<task>-v3.npz` files in --output-dir (default: stop with one line)"""


def task_root(root: str) -> str:
    """`<root>/metaworld` if there, else `root` itself (the user pointed at the metaworld folder)."""
    if not os.path.isdir(root):
        raise GoSkillError(
            f"--official-root {root}: folder not found (expected the folder holding metaworld/<task>-v2/)"
        )
    sub = os.path.join(root, "metaworld")
    return sub if os.path.isdir(sub) else root


def resolve_import_tasks(spec: str | None, folder: str) -> list[str]:
    """v3 task names: from --tasks (v2 names mapped to v3), or from the `<task>-v2` folders found."""
    if spec is not None:
        names = spec if spec.lower() in TASK_SETS else ",".join(n.strip().removesuffix("-v2") for n in spec.split(","))
        return resolve_tasks(names)
    found = sorted(n for n in os.listdir(folder) if n.endswith("-v2") and os.path.isdir(os.path.join(folder, n)))
    unknown = [n for n in found if n.removesuffix("-v2") + "-v3" not in TASK_SETS["mt50"]]
    if unknown:
        raise GoSkillError(
            f"{os.path.join(folder, unknown[0])}: task folder: expected <task>-v2 of a MetaWorld MT50 task "
            f"(or pass --tasks)"
        )
    if not found:
        raise GoSkillError(f"{folder}: no <task>-v2 folders (expected the authors' layout metaworld/<task>-v2/<i>.npz)")
    return [n.removesuffix("-v2") + "-v3" for n in found]


def episode_files(folder: str, n: int, mode: str, explicit: bool) -> list[str]:
    """Paths of episodes 0..n-1 (numeric file index, the collection order); one line if one is missing."""
    if not os.path.isdir(folder):
        raise GoSkillError(f"{folder}: task folder not found (expected the authors' per-episode files <i>.npz there)")
    have = {
        int(s[:-4])
        for s in os.listdir(folder)
        if s.endswith(".npz") and s[:-4].isdigit() and str(int(s[:-4])) == s[:-4]
    }
    missing = next((i for i in range(n) if i not in have), None)
    if missing is not None:
        how = f"--episodes {n}" if explicit else f"--mode {mode}"
        raise GoSkillError(
            f"{os.path.join(folder, f'{missing}.npz')}: episode file missing ({how} reads episodes 0..{n - 1}, "
            f"{len(have)} files found; --episodes N imports the first N)"
        )
    extra = sum(i >= n for i in have)
    if extra:
        print(f"{folder}: {extra} episode files with index >= {n} not imported (the first {n} are)")
    return [os.path.join(folder, f"{i}.npz") for i in range(n)]


# key -> trailing dims per step; rewards / terminals may be stored (T,) or (T, 1)
SOURCE_KEYS = {
    "observations": (OBS_DIM,),
    "actions": (ACT_DIM,),
    "rewards": (),
    "next_observations": (OBS_DIM,),
    "terminals": (),
}


def read_source_array(path: str, data, key: str) -> np.ndarray:
    """One array of an authors' episode file, as (500, *dims), checked; one line naming file and key otherwise."""
    dims = SOURCE_KEYS[key]
    want = (EPISODE_LEN, *dims)
    name = key if key in data.files or key != "terminals" or "dones" not in data.files else "dones"
    if name not in data.files:
        raise DatasetError(f"{path}: key '{key}': missing (expected a numeric array of shape {want})")
    try:
        arr = data[name]
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: key '{name}': unreadable ({type(e).__name__}: {e})") from None
    if arr.dtype.kind not in "fiub":
        raise DatasetError(f"{path}: key '{name}': expected a numeric array, found dtype {arr.dtype}")
    if not dims and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim == len(want) and arr.shape[1:] == dims and arr.shape[0] != EPISODE_LEN:
        raise DatasetError(
            f"{path}: key '{name}': expected a {EPISODE_LEN}-step episode, shape {want}, found {arr.shape} "
            f"(the project's files hold whole {EPISODE_LEN}-step MetaWorld episodes; no padding)"
        )
    if arr.shape != want:
        raise DatasetError(f"{path}: key '{name}': expected shape {want}, found {arr.shape}")
    if arr.dtype.kind == "f":
        bad = ~np.isfinite(arr) | (np.abs(arr) > 1e18)  # 1e18: the loader's bound (squares overflow float32)
        if bad.any():
            t = int(np.argwhere(bad)[0][0])
            raise DatasetError(
                f"{path}: key '{name}': expected finite values below 1e18, found {arr[bad][0]} at step {t}"
            )
    return arr


def read_episode(path: str) -> tuple[dict, int]:
    """-> ({observations [501, 39], actions, rewards, terminals}, number of action values clipped to [-1, 1])."""
    try:
        data = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: unreadable or truncated .npz ({type(e).__name__}: {e})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise DatasetError(f"{path}: not an .npz archive (found a single {type(data).__name__}); expected one episode")
    with data:
        a = {k: read_source_array(path, data, k) for k in SOURCE_KEYS}
    obs, nxt = a["observations"].astype(np.float32), a["next_observations"].astype(np.float32)
    gap = np.abs(nxt[:-1] - obs[1:]).max(1)
    if gap.max() > 1e-5:
        t = int(np.argmax(gap > 1e-5))
        raise DatasetError(
            f"{path}: key 'next_observations': expected next_observations[t] == observations[t+1] "
            f"(one continuous episode), found a difference of {gap[t]:.3g} at step {t}"
        )
    act = a["actions"].astype(np.float32)
    clipped = int((np.abs(act) > 1.0).sum())
    ep = {
        "observations": np.concatenate([obs, nxt[-1:]]),  # s_0..s_500
        "actions": np.clip(act, -1.0, 1.0),
        "rewards": a["rewards"].astype(np.float32),
        "terminals": a["terminals"] != 0,
    }
    return ep, clipped


def import_task(task: str, files: list[str], args: Args, path: str) -> dict:
    """Read one task's episodes, write its `.npz` to `path` (atomic); -> summary."""
    t0 = time.time()
    d = empty_episodes(len(files), 0)
    d["timeouts"][:, -1] = True  # every episode is a whole 500-step MetaWorld episode
    clipped = 0
    for e, f in enumerate(progress(files, desc=task, leave=False)):  # every file checked before the env is built
        ep, c = read_episode(f)
        for k, v in ep.items():
            d[k][e] = v
        clipped += c
    env, goals = make_task_env(task, args.benchmark_seed)
    env.set_task(goals[0])
    # not stored by the authors (metadata positions_stored: false); the task's reset-position size, as collected
    d["rand_vec"] = np.full((len(files), len(env._last_rand_vec)), np.nan)  # float64, as empty_episodes
    env.close()
    meta = {
        "format_version": FORMAT_VERSION,
        "task": task,
        "benchmark_seed": args.benchmark_seed,
        "benchmark_seed_known": False,  # the authors' data records no benchmark seed
        "behavior": "official-sac-replay",
        "goals": "unknown",
        "env_seed": None,
        "positions_stored": False,  # rand_vec is NaN: replays from stored positions are refused
        "success_stored": False,  # success is all False: the authors' files have no info["success"]
        "source": {
            "layout": SOURCE,
            "task": task.removesuffix("-v3") + "-v2",
            "mode": args.mode,
            "files": f"0.npz..{len(files) - 1}.npz",
            "actions_clipped": clipped,
            "terminals_true": int(d["terminals"].sum()),
        },
        "args": asdict(args),
        "packages": package_versions(),
        "conversion_seconds": time.time() - t0,
    }
    save_npz_atomic(path, d, meta)
    if clipped:
        print(f"{task}: {clipped} action values outside [-1, 1] clipped (MetaWorld executes the clipped action)")
    ret = d["rewards"].sum(1)
    return {"episodes": len(files), "mean_return": float(ret.mean()), "max_return": float(ret.max())}


def main(args: Args) -> None:
    if args.episodes is not None:
        require_counts(("--episodes", args.episodes))
    n = args.episodes if args.episodes is not None else MODE_EPISODES[args.mode]
    folder = task_root(args.official_root)
    tasks = resolve_import_tasks(args.tasks, folder)
    outputs = {t: os.path.join(args.output_dir, f"{t}.npz") for t in tasks}
    existing = [p for p in outputs.values() if os.path.exists(p)]
    if existing and not args.overwrite:
        raise GoSkillError(f"{existing[0]}: exists; pass --overwrite to replace it, or another --output-dir")
    # every task's file list first: a missing folder or episode stops the import before any reading
    files = {
        t: episode_files(os.path.join(folder, t.removesuffix("-v3") + "-v2"), n, args.mode, args.episodes is not None)
        for t in tasks
    }
    ensure_writable(args.output_dir)
    staging = os.path.join(args.output_dir, f".import_official.tmp.{os.getpid()}")
    try:
        rows = {}
        for t in tasks:
            rows[t] = import_task(t, files[t], args, os.path.join(staging, f"{t}.npz"))
            load_task_dataset(os.path.join(staging, f"{t}.npz"))  # the file reads back as every stage reads it
        for t in tasks:  # every task read: move the files in
            os.replace(os.path.join(staging, f"{t}.npz"), outputs[t])
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    print(f"imported {len(tasks)} tasks x {n} episodes ({args.mode}) into {args.output_dir}:")
    print("| task | episodes | mean return | max return |\n|---|---|---|---|")
    for t, r in rows.items():
        print(f"| {t} | {r['episodes']} | {r['mean_return']:.1f} | {r['max_return']:.1f} |")
    print("metadata: positions_stored false (replay tools refuse), success_stored false, benchmark_seed_known false")


if __name__ == "__main__":
    cli(main, Args)
