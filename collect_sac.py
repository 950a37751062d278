"""Stage 1 of GO-Skill: the offline multi-task MetaWorld v3 dataset.

Reads:  nothing (it runs MetaWorld).
Writes: `<data-dir>/<task>.npz`, one file per task (schema in README.md, "Dataset schema").

Paper: appendix A. The paper's data is SAC-Replay (He et al., 2023): a SAC agent is trained
from scratch on each task with random goals, and *every* transition it sees, in collection
order, is the dataset, so it spans random to expert behaviour. Near-Optimal is the whole
replay, Sub-Optimal its first 50 % (a choice made at load time here, see `load_task_dataset`).

Two behaviours:
  --behavior sac       CleanRL-style SAC (twin Q, target nets, automatic entropy tuning,
                       256x256 MLPs), the paper's data. 2M steps per task is a cluster job:
                       one task per job (README, "Cluster-scale SAC collection").
  --behavior scripted  MetaWorld's scripted expert plus Gaussian action noise whose std decays
                       linearly over the task's episodes from --noise-start to --noise-end:
                       a fast stand-in for the random -> expert progression of SAC-Replay.

Run:
  python collect_sac.py --behavior scripted --tasks mt10 --episodes-per-task 50 --num-workers 2
  python collect_sac.py --tasks reach-v3 --total-timesteps 2000000        # SAC, one task

Every later stage reads the data through `load_datasets` / `load_task_dataset` of this file.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import random
import sys
import time
import warnings
import zipfile
import zlib
from dataclasses import asdict, dataclass
from importlib import metadata as importlib_metadata
from typing import Literal, Optional

import numpy as np

warnings.filterwarnings("ignore", message="Constant.s. may be too high")  # MetaWorld scripted policies

FORMAT_VERSION = 2  # bump when the .npz schema changes; the loader refuses other versions
# v2: random-goal setting (a fresh object/goal position per episode) and `rand_vec` per episode
EPISODE_LEN = 500  # MetaWorld's max_path_length: step 500 returns truncated=True
OBS_DIM = 39  # 18 current + 18 previous hand/object features + 3 goal
ACT_DIM = 4
N_GOALS = 50  # every MetaWorld task has 50 pre-sampled goals

# Paper appendix A, Table "Detailed task set" (v2 names -> v3 names); MT10 is MetaWorld's own.
MT10 = ["reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close"]
MT30 = ["basketball", "bin-picking", "button-press-topdown", "button-press", "button-press-wall",
        "coffee-button", "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close",
        "door-lock", "door-open", "door-unlock", "drawer-close", "drawer-open", "faucet-close",
        "faucet-open", "hand-insert", "handle-press-side", "handle-press", "handle-pull-side",
        "handle-pull", "lever-pull", "peg-insert-side", "pick-out-of-hole", "pick-place-wall",
        "push-back", "push", "reach"]
ML45_TEST = ["bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert"]
MT50 = ["assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
        "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button",
        "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock",
        "door-open", "door-unlock", "hand-insert", "drawer-close", "drawer-open", "faucet-open",
        "faucet-close", "hammer", "handle-press-side", "handle-press", "handle-pull-side",
        "handle-pull", "lever-pull", "pick-place-wall", "pick-out-of-hole", "pick-place",
        "plate-slide", "plate-slide-side", "plate-slide-back", "plate-slide-back-side",
        "peg-insert-side", "peg-unplug-side", "soccer", "stick-push", "stick-pull", "push",
        "push-wall", "push-back", "reach", "reach-wall", "shelf-place", "sweep-into", "sweep",
        "window-open", "window-close"]
TASK_SETS = {
    "mt10": MT10,
    "mt30": MT30,
    "mt50": MT50,
    "ml45-train": [t for t in MT50 if t not in ML45_TEST],
    "ml45-test": ML45_TEST,
}
TASK_SETS = {k: [f"{t}-v3" for t in v] for k, v in TASK_SETS.items()}


@dataclass
class Args:
    exp_name: str = "collect_sac"
    """the name of this experiment (TensorBoard run name prefix)"""
    seed: int = 1
    """seed of the behaviour policy (action noise, SAC initialisation and sampling)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """use CUDA for the SAC networks (off by default: a 256x256 MLP at batch 256 with one env step per update is
    bound by per-step launches and transfers, so one CPU thread is as fast; each worker would also open its own
    CUDA context on GPU 0)"""
    track: bool = False
    """log to Weights & Biases as well as TensorBoard"""
    data_dir: str = "data"
    """folder that receives `<task>.npz`"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train, ml45-test) or a comma list of task names"""
    benchmark_seed: int = 0
    """seed of `metaworld.MT1(task, seed=...)` (the env's task data; with --goals fixed also the 50 goals)"""
    goals: Literal["random", "fixed"] = "random"
    """random: the paper's random-goal setting, a fresh object/goal position at every reset from the env's
    seeded RNG; fixed: MetaWorld's convention, episode e on the e mod 50-th of the 50 pre-sampled goals"""
    behavior: Literal["sac", "scripted"] = "sac"
    """`sac`: SAC-Replay (the paper's data); `scripted`: noisy scripted expert (fast stand-in)"""
    overwrite: bool = False
    """re-collect tasks whose complete file already exists (default: skip them)"""
    num_workers: int = 1
    """tasks run in this many processes on one machine, one thread each"""

    # --behavior scripted
    episodes_per_task: int = 200
    """scripted: number of full 500-step episodes per task"""
    noise_start: float = 1.0
    """scripted: Gaussian action-noise std of the first (non-random) episode"""
    noise_end: float = 0.0
    """scripted: action-noise std of the last episode (linear decay in between)"""
    random_episodes: int = 0
    """scripted: the first episodes use uniform random actions (like SAC's warm-up)"""

    # --behavior sac (CleanRL sac_continuous_action.py defaults unless noted)
    total_timesteps: int = 2_000_000
    """sac: environment steps per task (paper: 2M transitions per task); rounded up to whole episodes"""
    learning_starts: int = 5_000
    """sac: uniform random actions before the first gradient update"""
    batch_size: int = 256
    """sac: batch size sampled from the replay (the replay is the dataset itself)"""
    gamma: float = 0.99
    """sac: discount factor"""
    tau: float = 0.005
    """sac: target smoothing coefficient"""
    policy_lr: float = 3e-4
    """sac: learning rate of the actor"""
    q_lr: float = 1e-3
    """sac: learning rate of the Q networks and the entropy temperature"""
    policy_frequency: int = 2
    """sac: delayed actor updates (TD3 style): this many actor updates every this many steps"""
    target_network_frequency: int = 1
    """sac: target networks updated every this many steps"""
    alpha: float = 0.2
    """sac: entropy temperature when --no-autotune"""
    autotune: bool = True
    """sac: automatic entropy tuning"""
    eval_every: int = 50_000
    """sac: evaluate the deterministic policy every this many steps (logged to TensorBoard)"""
    eval_episodes: int = 10
    """sac: episodes per evaluation (goals in turn)"""
    checkpoint_every: int = 50_000
    """sac: write the agent and the data collected so far every this many steps"""
    stop_after: Optional[int] = None
    """sac: leave after this many steps of this invocation, as a time-limited cluster job would be
    killed (the last periodic checkpoint survives; `--resume` continues from it)"""
    resume: bool = False
    """sac: continue from `<data-dir>/sac_checkpoints/<task>.pt` without losing or duplicating transitions"""


# ----------------------------------------------------------------------------------------------
# Task names and environments
# ----------------------------------------------------------------------------------------------
def resolve_tasks(spec: str) -> list[str]:
    """`mt10` or `reach-v3,push` -> list of v3 task names. Unknown names raise GoSkillError."""
    if spec.lower() in TASK_SETS:
        return list(TASK_SETS[spec.lower()])
    names = [s.strip() for s in spec.split(",") if s.strip()]
    names = [n if n.endswith("-v3") else f"{n}-v3" for n in names]
    unknown = [n for n in names if n not in TASK_SETS["mt50"]]
    if unknown or not names:
        raise GoSkillError(
            f"--tasks: unknown task {', '.join(unknown) or repr(spec)}; valid: named sets "
            f"{', '.join(TASK_SETS)} or task names {', '.join(TASK_SETS['mt50'])}")
    return list(dict.fromkeys(names))


def make_task_env(task: str, benchmark_seed: int):
    """One goal-observable MetaWorld env for `task` and its 50 goals (`env.set_task(goals[g])`).

    `metaworld.MT1(task, seed=benchmark_seed)` draws the same 50 goals for a task whatever other
    tasks a run uses (an `MT50(seed=...)` would draw them in sequence over all 50 tasks). Used by
    every stage, including the evaluation of ML45's held-out tasks (goal visible, facts.md).
    """
    import metaworld

    benchmark = metaworld.MT1(task, seed=benchmark_seed)
    env = benchmark.train_classes[task]()
    return env, list(benchmark.train_tasks)


def task_seed(seed: int, task: str, stream: str = "data") -> int:
    """A per-task seed that does not depend on the task's position in --tasks.

    `stream` separates the seed streams: "data" (collection) and "eval" (evaluate.py) hash to
    different seeds, so evaluation positions are fresh draws, not the data's.
    """
    salt = task if stream == "data" else f"{stream}/{task}"
    return (seed * 1_000_003 + zlib.crc32(salt.encode())) % (2**31)


class GoalSampler:
    """Where each episode of one env starts: the random-goal setting, or MetaWorld's 50 fixed goals.

    random (paper, appendix A: "both objects and goals are reset randomly at the start of each
    episode"; official release: `_freeze_rand_vec = False`): after `set_task`, every `reset()` draws a
    fresh position from the env's own RNG, seeded once with `seed`. fixed: episode e on goal e mod 50.
    `reset(env)` -> (obs, rand_vec), rand_vec being the position the episode runs on (3-6 floats).
    """

    def __init__(self, env, goals: list, mode: str, seed: int):
        if mode not in ("random", "fixed"):
            raise GoSkillError(f"--goals: expected random or fixed, found {mode!r}")
        self.env, self.goals, self.mode, self.episode = env, goals, mode, 0
        env.set_task(goals[0])
        env.seed(seed)
        if mode == "random":
            env._freeze_rand_vec = False
            env.seeded_rand_vec = True

    def goal_index(self) -> int:
        """The fixed goal of the next episode, or -1 (random)."""
        return self.episode % N_GOALS if self.mode == "fixed" else -1

    def reset(self):
        if self.mode == "fixed":
            self.env.set_task(self.goals[self.episode % N_GOALS])
        self.episode += 1
        obs, _ = self.env.reset()
        return obs, np.array(self.env._last_rand_vec, dtype=np.float64)


def replay_reset(env, goals: list, rand_vec: np.ndarray):
    """Reset `env` onto a stored episode's position (its `rand_vec`): stepping the stored actions from
    here reproduces the episode (observations to ~1e-8, rewards to ~1e-7)."""
    env.set_task(goals[0])
    env._last_rand_vec = np.array(rand_vec, dtype=np.float64).copy()
    env._freeze_rand_vec = True
    return env.reset()[0]


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "torch", "metaworld", "mujoco", "gymnasium"):
        try:
            out[pkg] = importlib_metadata.version(pkg)
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = None
    return out


# ----------------------------------------------------------------------------------------------
# The dataset file: atomic write and a validating loader
# ----------------------------------------------------------------------------------------------
class GoSkillError(Exception):
    """Bad input to a stage (file, flag or checkpoint). The message is one line; stages exit with it."""


def progress(iterable=None, total: Optional[int] = None, desc: str = "", enabled: bool = True, **tqdm_kwargs):
    """A tqdm bar on a terminal; otherwise (nohup, cluster logs) a plain line every ~30 s with the
    step, the last postfix (loss ...), iterations per second and the ETA. Same interface: iterate,
    `update(n)`, `set_postfix(...)`, `close()`."""
    if sys.stderr.isatty() or not enabled:
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, disable=not enabled, **tqdm_kwargs)
    return _LogProgress(iterable, total, desc, tqdm_kwargs.get("initial", 0))


class _LogProgress:
    EVERY = 30.0  # seconds between lines

    def __init__(self, iterable, total, desc, initial):
        self.iterable, self.desc, self.n, self.postfix = iterable, desc, initial, ""
        self.total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
        self.start_n, self.t0 = initial, time.time()
        self.last = self.t0

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.update(1)

    def set_postfix(self, **kw):
        self.postfix = " ".join(f"{k}={v}" for k, v in kw.items())

    def update(self, n: int = 1):
        self.n += n
        now = time.time()
        if now - self.last >= self.EVERY:
            self.last = now
            rate = (self.n - self.start_n) / max(now - self.t0, 1e-9)
            eta = f", ETA {((self.total - self.n) / rate):.0f}s" if self.total and rate > 0 else ""
            of = f"/{self.total}" if self.total else ""
            print(f"{self.desc}: {self.n}{of} ({rate:.1f} it/s{eta}) {self.postfix}".rstrip(), flush=True)

    def close(self):
        pass


def require_counts(*flags: tuple[str, int], minimum: int = 1) -> None:
    """Counts such as --episodes-per-task must be >= minimum: one error line naming the flag, before any work."""
    for flag, value in flags:
        if value < minimum:
            raise GoSkillError(f"{flag} {value}: expected a whole number >= {minimum}")


def require(ok: bool, flag: str, value, expected: str) -> None:
    """One error line `--flag value: expected ...` unless `ok`."""
    if not ok:
        raise GoSkillError(f"{flag} {value}: expected {expected}")


def pick_device(want_cuda: bool, prefix: str = ""):
    """CUDA if asked for and usable, else the CPU, with a warning when --cuda falls back (every stage)."""
    import torch

    if want_cuda and not torch.cuda.is_available():
        print(f"{prefix}warning: --cuda is on but no usable CUDA device was found; running on the CPU")
    return torch.device("cuda" if want_cuda and torch.cuda.is_available() else "cpu")


def ensure_writable(*folders: str) -> None:
    """Create every output folder and test-write it before any work, so a run does not fail at its first
    write after hours of training. One line naming the folder and the reason."""
    for folder in folders:
        probe = os.path.join(folder, f".write_test.{os.getpid()}")
        try:
            os.makedirs(folder, exist_ok=True)
            with open(probe, "w") as f:
                f.write("ok")
            os.remove(probe)
        except OSError as e:
            raise GoSkillError(f"{folder}: output folder not writable ({e.strerror or type(e).__name__})") from None


class Interrupted(GoSkillError):
    """A run stopped on purpose before it finished (SAC `--stop-after`)."""


class DatasetError(GoSkillError):
    """A dataset file is missing, truncated, foreign or inconsistent."""


def empty_episodes(n: int, rand_vec_dim: int) -> dict[str, np.ndarray]:
    """Pre-allocated arrays for `n` full episodes (the on-disk schema, minus metadata)."""
    return {
        "observations": np.zeros((n, EPISODE_LEN + 1, OBS_DIM), np.float32),  # s_0..s_500
        "actions": np.zeros((n, EPISODE_LEN, ACT_DIM), np.float32),
        "rewards": np.zeros((n, EPISODE_LEN), np.float32),
        "terminals": np.zeros((n, EPISODE_LEN), bool),
        "timeouts": np.zeros((n, EPISODE_LEN), bool),
        "success": np.zeros((n, EPISODE_LEN), bool),  # info["success"] after each step
        "goal_index": np.full((n,), -1, np.int64),  # which of the 50 fixed goals (--goals fixed), else -1
        "rand_vec": np.zeros((n, rand_vec_dim), np.float64),  # each episode's reset position (object, goal)
        "collection_order": np.arange(n, dtype=np.int64),  # episode order of collection
    }


# key -> (dtype kind, shape with N = episodes); optional keys are checked when present
SCHEMA = {
    "observations": (np.float32, ("N", EPISODE_LEN + 1, OBS_DIM)),
    "actions": (np.float32, ("N", EPISODE_LEN, ACT_DIM)),
    "rewards": (np.float32, ("N", EPISODE_LEN)),
    "terminals": (np.bool_, ("N", EPISODE_LEN)),
    "timeouts": (np.bool_, ("N", EPISODE_LEN)),
    "success": (np.bool_, ("N", EPISODE_LEN)),
    "goal_index": (np.int64, ("N",)),
    "collection_order": (np.int64, ("N",)),
    "rand_vec": (np.float64, ("N", "D")),  # D: 3-6 floats by task
}
OPTIONAL = {"noise_std": (np.float32, ("N",))}


def atomic_write(path: str, write) -> None:
    """The one atomic writer of every stage: `write(f)` into a temporary file in the same folder, fsync,
    rename over `path`. A kill or a full disk leaves the previous file (or none), never half a file and no
    temporary file; an OS error ends in one line naming the path and the reason."""
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise GoSkillError(f"{path}: could not write ({e.strerror or type(e).__name__}); "
                           f"the previous file, if any, is unchanged") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_npz_atomic(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write `path` so that a kill mid-write leaves the previous file or none, never half a file."""
    # a file object: np.savez would append ".npz" to a str path
    atomic_write(path, lambda f: np.savez(f, metadata=np.array(json.dumps(meta)), **arrays))


def read_metadata(path: str) -> dict:
    """The JSON metadata entry of a dataset file (raises DatasetError)."""
    data, meta = _open_npz(path)
    data.close()
    return meta


def _open_npz(path: str):
    if not os.path.exists(path):
        raise DatasetError(f"{path}: file not found (run collect_sac.py for this task first)")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):  # a plain .npy saved under the .npz name
            raise DatasetError(f"{path}: not an .npz archive (found a single {type(data).__name__}); "
                               f"expected a GO-Skill dataset file from collect_sac.py")
        keys = set(data.files)
        if "metadata" not in keys:
            raise DatasetError(f"{path}: key 'metadata': missing (not a GO-Skill dataset file?)")
        meta = json.loads(str(data["metadata"]))
    except DatasetError:
        if hasattr(data, "close"):
            data.close()
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: unreadable or truncated .npz ({type(e).__name__}: {e})") from None
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        found = meta.get("format_version") if isinstance(meta, dict) else type(meta).__name__
        data.close()
        hint = " (an old-format file: re-collect it with collect_sac.py --overwrite)" if isinstance(found, int) and \
            found < FORMAT_VERSION else ""
        raise DatasetError(f"{path}: key 'metadata.format_version': expected {FORMAT_VERSION}, found {found}{hint}")
    return data, meta


def load_task_dataset(path: str, quality: str = "near-optimal") -> dict:
    """Load and validate one task file; return its episodes in collection order.

    quality: `near-optimal` = every episode; `sub-optimal` = the first 50 % of the task's
    transitions in collection order (paper appendix A). Episodes are whole 500-step episodes, so
    that is the first floor(N/2) episodes (at least one).
    Returns a dict with the arrays of SCHEMA (plus noise_std if present) and `metadata`.
    """
    data, meta = _open_npz(path)
    try:
        out = _validated_arrays(path, data)
    finally:
        data.close()
    n = out["rewards"].shape[0]
    order = np.argsort(out["collection_order"], kind="stable")
    out = {k: v[order] for k, v in out.items()}
    if quality == "sub-optimal":
        out = {k: v[: max(1, n // 2)] for k, v in out.items()}
    elif quality != "near-optimal":
        raise GoSkillError(f"--data-quality: expected near-optimal or sub-optimal, found {quality!r}")
    out["metadata"] = meta
    return out


def _validated_arrays(path: str, data) -> dict:
    """Every key of SCHEMA (and OPTIONAL, if present) checked for dtype, shape, finiteness and range."""
    out, n = {}, None
    for key, (dtype, shape) in {**SCHEMA, **{k: v for k, v in OPTIONAL.items() if k in data.files}}.items():
        if key not in data.files:
            raise DatasetError(f"{path}: key '{key}': missing (expected {np.dtype(dtype).name} array of shape {shape})")
        try:
            arr = data[key]
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
            raise DatasetError(f"{path}: key '{key}': unreadable ({type(e).__name__}: {e})") from None
        if arr.dtype != dtype:
            raise DatasetError(f"{path}: key '{key}': expected dtype {np.dtype(dtype).name}, found {arr.dtype}")
        n = arr.shape[0] if (n is None and arr.ndim) else n
        want = tuple(n if s == "N" else (arr.shape[1] if s == "D" and arr.ndim == 2 and arr.shape[1] else s)
                     for s in shape)
        if arr.shape != want:
            raise DatasetError(f"{path}: key '{key}': expected shape {want}, found {arr.shape}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise DatasetError(f"{path}: key '{key}': expected finite values, found NaN or inf")
        if arr.dtype == np.float32 and arr.size and np.abs(arr).max() > 1e18:  # its square would overflow float32
            raise DatasetError(f"{path}: key '{key}': expected |values| <= 1e18 (their squares overflow float32), "
                               f"found {np.abs(arr).max():.3g}")
        out[key] = arr
    if n == 0:
        raise DatasetError(f"{path}: key 'observations': expected at least one episode, found 0")
    if np.abs(out["actions"]).max() > 1.0:
        raise DatasetError(f"{path}: key 'actions': expected values in [-1, 1], found max |a| = "
                           f"{np.abs(out['actions']).max():.3f}")
    if out["goal_index"].min() < -1 or out["goal_index"].max() >= N_GOALS:
        raise DatasetError(f"{path}: key 'goal_index': expected values in [-1, {N_GOALS}) (-1: random goal), found "
                           f"[{out['goal_index'].min()}, {out['goal_index'].max()}]")
    return out


def load_datasets(data_dir: str, tasks: list[str], quality: str = "near-optimal",
                  benchmark_seed: Optional[int] = None) -> dict[str, dict]:
    """Load `<data_dir>/<task>.npz` for every task (validated, see `load_task_dataset`).

    All files must share one benchmark seed (the goals), or `benchmark_seed` if given.
    """
    out = {}
    for task in tasks:
        path = os.path.join(data_dir, f"{task}.npz")
        d = load_task_dataset(path, quality)
        if d["metadata"].get("task") != task:
            raise DatasetError(f"{path}: key 'metadata.task': expected {task}, found {d['metadata'].get('task')}")
        seed = d["metadata"].get("benchmark_seed")
        if benchmark_seed is None:
            benchmark_seed = seed
        elif seed != benchmark_seed:
            raise DatasetError(f"{path}: key 'metadata.benchmark_seed': expected {benchmark_seed} "
                               f"(as the other files), found {seed}")
        out[task] = d
    return out


def data_fingerprint(data: dict[str, dict], quality: str) -> dict:
    """What a checkpoint was trained on: per task the episode count and the reward sum (any change of the
    data, the split or the task list changes it), so a resume on other data stops with one line."""
    return {"data_quality": quality,
            **{t: [int(d["rewards"].shape[0]), round(float(d["rewards"].sum(dtype=np.float64)), 3)]
               for t, d in data.items()}}


def dataset_summary(d: dict) -> dict:
    """Episodes, transitions, mean episode return and success rate (success at any step)."""
    return {
        "episodes": int(d["rewards"].shape[0]),
        "transitions": int(d["rewards"].size),
        "mean_return": float(d["rewards"].sum(1).mean()),
        "success_rate": float(d["success"].any(1).mean()),
    }


def make_metadata(task: str, args: Args, **extra) -> dict:
    return {"format_version": FORMAT_VERSION, "task": task, "benchmark_seed": args.benchmark_seed,
            "behavior": args.behavior, "goals": args.goals, "env_seed": task_seed(args.seed, task), "args": asdict(args), "packages": package_versions(), **extra}


# ----------------------------------------------------------------------------------------------
# --behavior scripted: noisy scripted expert
# ----------------------------------------------------------------------------------------------
def noise_schedule(args: Args) -> np.ndarray:
    """Per-episode action-noise std: linear from noise_start to noise_end; inf marks random episodes."""
    n = args.episodes_per_task
    std = np.linspace(args.noise_start, args.noise_end, max(n - args.random_episodes, 1))
    std = np.concatenate([np.full(args.random_episodes, np.inf), std])[:n]
    return std.astype(np.float32)


def collect_scripted(task: str, args: Args, position: int = 0) -> tuple[dict, dict]:
    from metaworld.policies import ENV_POLICY_MAP

    env, goals = make_task_env(task, args.benchmark_seed)
    sampler = GoalSampler(env, goals, args.goals, task_seed(args.seed, task))
    policy = ENV_POLICY_MAP[task]()
    rng = np.random.default_rng(task_seed(args.seed, task))
    n = args.episodes_per_task
    d = empty_episodes(n, len(env._last_rand_vec))
    stds = noise_schedule(args)
    for ep in progress(range(n), desc=task, position=position, leave=False):
        d["goal_index"][ep] = sampler.goal_index()
        obs, d["rand_vec"][ep] = sampler.reset()
        d["observations"][ep, 0] = obs
        noise = stds[ep] * rng.standard_normal((EPISODE_LEN, ACT_DIM))
        random_actions = np.isinf(stds[ep])
        obs_l, act_l, step_l = [], [], []  # filled per step, stored per episode (less per-step overhead)
        for t in range(EPISODE_LEN):
            if random_actions:
                act = rng.uniform(-1.0, 1.0, ACT_DIM)
            else:
                act = np.clip(policy.get_action(obs) + noise[t], -1.0, 1.0)
            act = act.astype(np.float32)  # step with exactly the stored action, so replays match
            obs, rew, term, trunc, info = env.step(act)
            obs_l.append(obs)
            act_l.append(act)
            step_l.append((rew, term, trunc, info["success"] > 0))
        d["observations"][ep, 1:] = obs_l
        d["actions"][ep] = act_l
        rew, term, trunc, succ = zip(*step_l)
        d["rewards"][ep], d["terminals"][ep], d["timeouts"][ep], d["success"][ep] = rew, term, trunc, succ
    d["noise_std"] = np.where(np.isinf(stds), -1.0, stds).astype(np.float32)  # -1 = uniform random
    return d, make_metadata(task, args)


# ----------------------------------------------------------------------------------------------
# --behavior sac: CleanRL-style SAC whose replay is the dataset
# ----------------------------------------------------------------------------------------------
def sac_networks():
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    LOG_STD_MAX, LOG_STD_MIN = 2, -5

    class SoftQNetwork(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1 = nn.Linear(OBS_DIM + ACT_DIM, 256)
            self.fc2 = nn.Linear(256, 256)
            self.fc3 = nn.Linear(256, 1)

        def forward(self, x, a):
            x = F.relu(self.fc1(torch.cat([x, a], 1)))
            return self.fc3(F.relu(self.fc2(x)))

    class Actor(nn.Module):
        """Tanh-squashed Gaussian; MetaWorld's action space is [-1, 1], so no rescaling."""

        def __init__(self):
            super().__init__()
            self.fc1 = nn.Linear(OBS_DIM, 256)
            self.fc2 = nn.Linear(256, 256)
            self.fc_mean = nn.Linear(256, ACT_DIM)
            self.fc_logstd = nn.Linear(256, ACT_DIM)

        def forward(self, x):
            x = F.relu(self.fc2(F.relu(self.fc1(x))))
            log_std = torch.tanh(self.fc_logstd(x))
            log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
            return self.fc_mean(x), log_std

        def get_action(self, x):
            mean, log_std = self(x)
            normal = torch.distributions.Normal(mean, log_std.exp())
            x_t = normal.rsample()
            y_t = torch.tanh(x_t)
            log_prob = normal.log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)
            return y_t, log_prob.sum(1, keepdim=True), torch.tanh(mean)

    return SoftQNetwork, Actor


def collect_sac(task: str, args: Args, position: int = 0) -> tuple[dict, dict]:
    import torch
    import torch.nn.functional as F
    from torch.utils.tensorboard import SummaryWriter

    SoftQNetwork, Actor = sac_networks()
    seed = task_seed(args.seed, task)
    random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = pick_device(args.cuda, f"[{task}] ")
    print(f"[{task}] SAC device: {device.type}")
    rng = np.random.default_rng(seed)

    n_ep = -(-args.total_timesteps // EPISODE_LEN)  # whole episodes
    total = n_ep * EPISODE_LEN
    env, goals = make_task_env(task, args.benchmark_seed)
    eval_env, _ = make_task_env(task, args.benchmark_seed)
    goal_sampler = GoalSampler(env, goals, args.goals, seed)
    eval_sampler = GoalSampler(eval_env, goals, args.goals, task_seed(args.seed, task, "sac-eval"))
    d = empty_episodes(n_ep, len(env._last_rand_vec))

    actor = Actor().to(device)
    qf1, qf2, qf1_target, qf2_target = (SoftQNetwork().to(device) for _ in range(4))
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    target_entropy = -float(ACT_DIM)
    log_alpha = torch.zeros(1, requires_grad=True, device=device)
    a_optimizer = torch.optim.Adam([log_alpha], lr=args.q_lr)
    # alpha stays a device tensor: no host sync per actor update (`.item()` only when logged)
    alpha = log_alpha.exp().detach() if args.autotune else torch.tensor(args.alpha, device=device)
    modules = dict(actor=actor, qf1=qf1, qf2=qf2, qf1_target=qf1_target, qf2_target=qf2_target,
                   q_optimizer=q_optimizer, actor_optimizer=actor_optimizer, a_optimizer=a_optimizer)

    ckpt_path = os.path.join(args.data_dir, "sac_checkpoints", f"{task}.pt")
    part_path = os.path.join(args.data_dir, "sac_checkpoints", f"{task}.partial.npz")
    start = 0
    if args.resume and not os.path.exists(ckpt_path):  # a job array's first start passes --resume too
        print(f"[{task}] --resume: no checkpoint at {ckpt_path}; starting fresh")
    if args.resume and os.path.exists(ckpt_path):
        try:  # to the CPU: RNG states must stay CPU ByteTensors; load_state_dict moves the rest to `device`
            ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except Exception as e:  # truncated or not a torch file
            raise DatasetError(f"{ckpt_path}: unreadable SAC checkpoint ({type(e).__name__}: "
                               f"{(str(e).splitlines() or ['empty or truncated file'])[0][:120]}); delete it to start the task "
                               f"afresh") from None
        for k, m in modules.items():
            m.load_state_dict(ck[k])
        with torch.no_grad():
            log_alpha.copy_(ck["log_alpha"])
        alpha = log_alpha.exp().detach() if args.autotune else torch.tensor(args.alpha, device=device)
        start = int(ck["global_step"])
        for key in ("total_timesteps", "benchmark_seed", "seed"):
            if ck["args"][key] != getattr(args, key):
                raise DatasetError(f"{ckpt_path}: field 'args.{key}': expected {getattr(args, key)} (this run), "
                                   f"found {ck['args'][key]}; resume with the same settings")
        part = load_task_dataset(part_path)
        done_ep = start // EPISODE_LEN
        # the partial file is written before the agent: a kill in between leaves it ahead, never behind
        if part["rewards"].shape[0] < done_ep:
            raise DatasetError(f"{part_path}: key 'rewards': expected at least {done_ep} episodes for checkpoint "
                               f"step {start}, found {part['rewards'].shape[0]}")
        for k in SCHEMA:
            d[k][:done_ep] = part[k][:done_ep]
        rng.bit_generator.state = json.loads(ck["numpy_rng"])
        for smp, key in ((goal_sampler, "env_rng"), (eval_sampler, "eval_env_rng")):  # the envs' position streams
            smp.env.np_random.bit_generator.state = json.loads(ck[key])
            smp.episode = int(ck[key + "_episode"])
        torch.set_rng_state(ck["torch_rng"])
        print(f"[{task}] resumed at step {start}")

    run_name = f"{task}__{args.exp_name}__{args.seed}"
    writer = SummaryWriter(os.path.join("runs", run_name))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    flat_obs = d["observations"].reshape(-1, OBS_DIM)  # view: episode e, step t -> row e*501+t

    def evaluate_policy() -> tuple[float, float]:
        succ, rets = [], []
        for _ in range(args.eval_episodes):
            o, _ = eval_sampler.reset()
            s, ret = False, 0.0
            for _ in range(EPISODE_LEN):
                with torch.no_grad():
                    a = actor.get_action(torch.as_tensor(o, dtype=torch.float32, device=device)[None])[2]
                o, r, _, _, info = eval_env.step(a[0].cpu().numpy())
                s, ret = s or info["success"] > 0, ret + r
            succ.append(s)
            rets.append(ret)
        return float(np.mean(succ)), float(np.mean(rets))

    def save_checkpoint(step: int) -> None:
        ep = step // EPISODE_LEN
        save_npz_atomic(part_path, {k: d[k][:ep] for k in SCHEMA},
                        make_metadata(task, args, partial=True, global_step=step))
        ck = {k: m.state_dict() for k, m in modules.items()}
        ck.update(log_alpha=log_alpha.detach().cpu(), global_step=step, torch_rng=torch.get_rng_state(),
                  numpy_rng=json.dumps(rng.bit_generator.state), format_version=FORMAT_VERSION, args=asdict(args))
        for smp, key in ((goal_sampler, "env_rng"), (eval_sampler, "eval_env_rng")):
            ck[key] = json.dumps(smp.env.np_random.bit_generator.state)
            ck[key + "_episode"] = smp.episode
        atomic_write(ckpt_path, lambda f: torch.save(ck, f))

    t0, obs, actor_loss = time.time(), None, torch.zeros(())
    bar = progress(total=total, initial=start, desc=task, position=position, leave=False, mininterval=1.0)
    for global_step in range(start, total):
        ep, t = divmod(global_step, EPISODE_LEN)
        if t == 0:
            d["goal_index"][ep] = goal_sampler.goal_index()
            obs, d["rand_vec"][ep] = goal_sampler.reset()
            d["observations"][ep, 0] = obs
        if global_step < args.learning_starts:
            action = rng.uniform(-1.0, 1.0, ACT_DIM).astype(np.float32)  # stored == executed
        else:
            with torch.no_grad():
                action = actor.get_action(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0][0].cpu().numpy()
        obs, rew, term, trunc, info = env.step(action)
        d["observations"][ep, t + 1] = obs
        d["actions"][ep, t], d["rewards"][ep, t] = action, rew
        d["terminals"][ep, t], d["timeouts"][ep, t], d["success"][ep, t] = term, trunc, info["success"] > 0

        if global_step >= args.learning_starts:
            # sample transitions seen so far; episode e step s -> obs row e*501+s, next row +1
            k = rng.integers(0, global_step + 1, args.batch_size)
            e, s = np.divmod(k, EPISODE_LEN)
            row = e * (EPISODE_LEN + 1) + s
            b_obs = torch.as_tensor(flat_obs[row], device=device)
            b_next = torch.as_tensor(flat_obs[row + 1], device=device)
            b_act = torch.as_tensor(d["actions"][e, s], device=device)
            b_rew = torch.as_tensor(d["rewards"][e, s], device=device)
            b_done = torch.as_tensor(d["terminals"][e, s], dtype=torch.float32, device=device)  # timeouts bootstrap
            with torch.no_grad():
                next_a, next_logp, _ = actor.get_action(b_next)
                min_q_next = torch.min(qf1_target(b_next, next_a), qf2_target(b_next, next_a)) - alpha * next_logp
                target_q = b_rew + (1 - b_done) * args.gamma * min_q_next.view(-1)
            qf1_a, qf2_a = qf1(b_obs, b_act).view(-1), qf2(b_obs, b_act).view(-1)
            qf_loss = F.mse_loss(qf1_a, target_q) + F.mse_loss(qf2_a, target_q)
            q_optimizer.zero_grad()
            qf_loss.backward()
            q_optimizer.step()

            if global_step % args.policy_frequency == 0:
                for _ in range(args.policy_frequency):
                    pi, log_pi, _ = actor.get_action(b_obs)
                    actor_loss = (alpha * log_pi - torch.min(qf1(b_obs, pi), qf2(b_obs, pi))).mean()
                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()
                    if args.autotune:
                        with torch.no_grad():
                            _, log_pi, _ = actor.get_action(b_obs)
                        alpha_loss = (-log_alpha.exp() * (log_pi + target_entropy)).mean()
                        a_optimizer.zero_grad()
                        alpha_loss.backward()
                        a_optimizer.step()
                        alpha = log_alpha.exp().detach()
            if global_step % args.target_network_frequency == 0:
                with torch.no_grad():
                    for net, tgt in ((qf1, qf1_target), (qf2, qf2_target)):
                        for p, tp in zip(net.parameters(), tgt.parameters()):
                            tp.mul_(1 - args.tau).add_(args.tau * p)
            if global_step % 100 == 0:
                writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, global_step)
                writer.add_scalar("losses/qf1_values", qf1_a.mean().item(), global_step)
                writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                writer.add_scalar("losses/alpha", float(alpha), global_step)

        step = global_step + 1
        if t == EPISODE_LEN - 1:
            writer.add_scalar("charts/episodic_return", d["rewards"][ep].sum(), step)
            writer.add_scalar("charts/episodic_success", float(d["success"][ep].any()), step)
            sps = (step - start) / (time.time() - t0)
            writer.add_scalar("charts/SPS", sps, step)
            bar.set_postfix(sps=f"{sps:.0f}", ret=f"{d['rewards'][ep].sum():.0f}")
        if step % args.eval_every == 0 or step == total:
            sr, ret = evaluate_policy()
            writer.add_scalar("charts/eval_success_rate", sr, step)
            writer.add_scalar("charts/eval_return", ret, step)
            print(f"[{task}] step {step}: eval success {sr:.2f} return {ret:.0f} ({(step - start) / (time.time() - t0):.1f} steps/s)")
        if step % EPISODE_LEN == 0 and (step % args.checkpoint_every == 0) and step < total:
            save_checkpoint(step)
        if step % 100 == 0:
            bar.update(100)
        if args.stop_after is not None and step - start >= args.stop_after:
            bar.close()
            raise Interrupted(f"{task}: stopped after {step - start} steps (--stop-after); "
                              f"--resume continues from the last checkpoint")
    bar.close()
    sps = (total - start) / max(time.time() - t0, 1e-9)
    print(f"[{task}] SAC: {total - start} steps in {time.time() - t0:.0f}s = {sps:.1f} steps/s")
    writer.close()
    return d, make_metadata(task, args, sac_steps_per_second=sps)


# ----------------------------------------------------------------------------------------------
# Fan-out over tasks
# ----------------------------------------------------------------------------------------------
def is_complete(path: str, task: Optional[str] = None, args: Optional[Args] = None) -> bool:
    """True: a complete, valid file exists (skip it). False: none, or a broken one (collect again).

    With `task` and `args`, a complete file made with other settings (task, behavior, benchmark
    seed, size) stops the run with one line instead of being silently reused or replaced.
    """
    try:
        d = load_task_dataset(path)
    except DatasetError:
        return False
    if args is None:
        return True
    m = d["metadata"]
    n_ep = args.episodes_per_task if args.behavior == "scripted" else -(-args.total_timesteps // EPISODE_LEN)
    want = {"task": task, "behavior": args.behavior, "benchmark_seed": args.benchmark_seed, "goals": args.goals}
    bad = [f"{k} {m.get(k)} (this run: {v})" for k, v in want.items() if m.get(k) != v]
    if d["rewards"].shape[0] != n_ep:
        bad.append(f"{d['rewards'].shape[0]} episodes (this run: {n_ep})")
    if bad:
        raise DatasetError(f"{path}: complete file made with other settings: {', '.join(bad)}; "
                           f"pass --overwrite to replace it, or another --data-dir")
    return True


def run_task(job: tuple[str, Args, int]) -> str:
    task, args, position = job
    import torch

    torch.set_num_threads(1)  # one thread per worker process
    if mp.parent_process() is not None:  # a worker: tqdm's default multiprocessing lock leaks a semaphore
        import threading

        from tqdm import tqdm

        tqdm.set_lock(threading.RLock())
    path = os.path.join(args.data_dir, f"{task}.npz")
    t0 = time.time()
    collect = collect_scripted if args.behavior == "scripted" else collect_sac
    arrays, meta = collect(task, args, position)
    meta["collection_seconds"] = time.time() - t0
    save_npz_atomic(path, arrays, meta)
    if args.behavior == "sac":  # the complete file supersedes the resume checkpoint
        ck_dir = os.path.join(args.data_dir, "sac_checkpoints")
        for suffix in (".pt", ".partial.npz"):
            p = os.path.join(ck_dir, task + suffix)
            if os.path.exists(p):
                os.remove(p)
        if os.path.isdir(ck_dir) and not os.listdir(ck_dir):
            os.rmdir(ck_dir)
    n = arrays["rewards"].size
    return f"{task}: {n} transitions in {time.time() - t0:.1f}s ({n / (time.time() - t0):.0f} steps/s)"


def check_args(args: Args) -> None:
    require_counts(("--num-workers", args.num_workers), ("--episodes-per-task", args.episodes_per_task),
                   ("--total-timesteps", args.total_timesteps), ("--batch-size", args.batch_size),
                   ("--policy-frequency", args.policy_frequency),
                   ("--target-network-frequency", args.target_network_frequency), ("--eval-every", args.eval_every),
                   ("--eval-episodes", args.eval_episodes), ("--checkpoint-every", args.checkpoint_every))
    require_counts(("--random-episodes", args.random_episodes), ("--learning-starts", args.learning_starts), minimum=0)
    require(args.noise_start >= 0 and args.noise_end >= 0, "--noise-start/--noise-end",
            f"{args.noise_start}/{args.noise_end}", "action-noise stds >= 0")
    require(0 < args.gamma <= 1, "--gamma", args.gamma, "a discount in (0, 1]")
    require(0 < args.tau <= 1, "--tau", args.tau, "a smoothing coefficient in (0, 1]")
    require(args.stop_after is None or args.stop_after >= 1, "--stop-after", args.stop_after, "a whole number >= 1")


def main(args: Args) -> None:
    check_args(args)
    tasks = resolve_tasks(args.tasks)
    ensure_writable(args.data_dir)
    todo = [t for t in tasks if args.overwrite or not is_complete(os.path.join(args.data_dir, f"{t}.npz"), t, args)]
    for t in tasks:
        if t not in todo:
            print(f"{t}: complete file exists, skipped (--overwrite to re-collect)")
    jobs = [(t, args, i % max(args.num_workers, 1)) for i, t in enumerate(todo)]
    t0 = time.time()
    if args.num_workers > 1 and len(jobs) > 1:
        os.environ["OMP_NUM_THREADS"] = "1"
        with mp.get_context("spawn").Pool(args.num_workers) as pool:
            for line in pool.imap_unordered(run_task, jobs):
                print(line, flush=True)
    else:
        for job in jobs:
            print(run_task(job), flush=True)
    if todo:
        print(f"collected {len(todo)} task(s) in {time.time() - t0:.1f}s")

    # Summary of the data under each quality split (loaded back through the validating loader)
    print("\n| task | split | episodes | transitions | mean return | success rate |\n|---|---|---|---|---|---|")
    for quality in ("near-optimal", "sub-optimal"):
        data = load_datasets(args.data_dir, tasks, quality)
        rows = {t: dataset_summary(d) for t, d in data.items()}
        for t, r in rows.items():
            print(f"| {t} | {quality} | {r['episodes']} | {r['transitions']} | {r['mean_return']:.1f} | {r['success_rate']:.3f} |")
        print(f"| **mean** | {quality} | {sum(r['episodes'] for r in rows.values())} | "
              f"{sum(r['transitions'] for r in rows.values())} | "
              f"{np.mean([r['mean_return'] for r in rows.values()]):.1f} | "
              f"{np.mean([r['success_rate'] for r in rows.values()]):.3f} |")


if __name__ == "__main__":
    import tyro

    try:
        main(tyro.cli(Args))
    except GoSkillError as e:
        sys.exit(f"error: {e}")
