"""Plumbing shared by every stage: not the algorithm. (The algorithm lives in the stage files; later stages
import the models and steps they build on from earlier stage files, as CleanRL's scripts use cleanrl_utils.)

- errors and the `cli` wrapper that turns them into one line and a non-zero exit;
- argument checks (`require`, `require_counts`, `ensure_writable`);
- files: the one atomic writer (`atomic_write`) and what uses it (datasets, checkpoints, JSON, text);
- the dataset format (schema, validating loader, quality splits) of `<data-dir>/<task>.npz`, and the loaded
  data on the training device (`EpisodeData`, `pooled_stats`);
- checkpoint load/validation (`load_checkpoint`, `build_from_checkpoint`, `restore_generator`);
- run setup: seeds, device, threads, bf16, the TensorBoard writer with the hyperparameter table (optionally
  mirrored to Weights & Biases with --track), progress lines that reach logs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import platform
import random
import sys
import time
import zipfile
from dataclasses import asdict
from importlib import metadata as importlib_metadata

import numpy as np
import torch

FORMAT_VERSION = 2  # bump when the .npz schema changes; the loader refuses other versions
# v2: random-goal setting (a fresh object/goal position per episode) and `rand_vec` per episode
EPISODE_LEN = 500  # MetaWorld's max_path_length: step 500 returns truncated=True
OBS_DIM = 39  # 18 current + 18 previous hand/object features + 3 goal
ACT_DIM = 4
N_GOALS = 50  # every MetaWorld task has 50 pre-sampled goals
CKPT_VERSION = 3  # 3: model configs default to the current layout (official); the policy names its class's module
RESULTS_VERSION = 1  # results.json of an evaluation (docs/data.md, "Checkpoints"); bump when its fields change


# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------
class GoSkillError(Exception):
    """Bad input to a stage (file, flag or checkpoint). The message is one line; stages exit with it."""


class DatasetError(GoSkillError):
    """A dataset file is missing, truncated, foreign or inconsistent."""


class CheckpointError(GoSkillError):
    """A checkpoint is missing, foreign, of another format version or does not match its inputs."""


def cli(main, args_class) -> None:
    """`main(tyro.cli(args_class))`; a GoSkillError ends the run with one line `error: ...` and exit code 1."""
    import tyro

    try:
        main(tyro.cli(args_class))
    except GoSkillError as e:
        sys.exit(f"error: {e}")


# ----------------------------------------------------------------------------------------------
# Argument checks
# ----------------------------------------------------------------------------------------------
def require_counts(*flags: tuple[str, int], minimum: int = 1) -> None:
    """Counts such as --episodes-per-task must be >= minimum: one error line naming the flag, before any work."""
    for flag, value in flags:
        if value < minimum:
            raise GoSkillError(f"{flag} {value}: expected a whole number >= {minimum}")


def require(ok: bool, flag: str, value, expected: str) -> None:
    """One error line `--flag value: expected ...` unless `ok`."""
    if not ok:
        raise GoSkillError(f"{flag} {value}: expected {expected}")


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


# ----------------------------------------------------------------------------------------------
# Files: one atomic writer for every file
# ----------------------------------------------------------------------------------------------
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
        raise GoSkillError(
            f"{path}: could not write ({e.strerror or type(e).__name__}); the previous file, if any, is unchanged"
        ) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_npz_atomic(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write `path` so that a kill mid-write leaves the previous file or none, never half a file."""
    # a file object: np.savez would append ".npz" to a str path
    atomic_write(path, lambda f: np.savez(f, metadata=np.array(json.dumps(meta)), **arrays))


def write_text(text: str, path: str) -> None:
    """Atomic text write: a good file is never left half-overwritten."""
    atomic_write(path, lambda f: f.write(text.encode()))


def write_json(obj: dict, path: str) -> None:
    write_text(json.dumps(obj, indent=1), path)


def save_atomic(obj: dict, path: str) -> None:
    """A checkpoint, written atomically (`atomic_write`)."""
    atomic_write(path, lambda f: torch.save(obj, f))


# ----------------------------------------------------------------------------------------------
# The dataset format: <data-dir>/<task>.npz (docs/data.md)
# ----------------------------------------------------------------------------------------------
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


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "torch", "metaworld", "mujoco", "gymnasium"):
        try:
            out[pkg] = importlib_metadata.version(pkg)
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = None
    return out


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
            raise DatasetError(
                f"{path}: not an .npz archive (found a single {type(data).__name__}); "
                f"expected a GO-Skill dataset file from collect_sac.py"
            )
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
        hint = (
            " (an old-format file: re-collect it with collect_sac.py --overwrite)"
            if isinstance(found, int) and found < FORMAT_VERSION
            else ""
        )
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
        out = _validated_arrays(path, data, meta)
    finally:
        data.close()
    order = np.argsort(out["collection_order"], kind="stable")
    out = quality_split({k: v[order] for k, v in out.items()}, quality)
    out["metadata"] = meta
    return out


def quality_split(d: dict, quality: str) -> dict:
    """Near-Optimal: every episode; Sub-Optimal: the first floor(N/2) (at least one), in collection order."""
    if quality not in ("near-optimal", "sub-optimal"):
        raise GoSkillError(f"--data-quality: expected near-optimal or sub-optimal, found {quality!r}")
    n = d["rewards"].shape[0] if quality == "near-optimal" else max(1, d["rewards"].shape[0] // 2)
    return {k: v[:n] for k, v in d.items() if k != "metadata"}


def _validated_arrays(path: str, data, meta: dict | None = None) -> dict:
    """Every key of SCHEMA (and OPTIONAL, if present) checked for dtype, shape, finiteness and range.

    A file whose metadata says `positions_stored: false` (data imported from elsewhere,
    scripts/import_official_data.py) holds NaN in `rand_vec`: allowed there, refused by replays
    (`require_stored_positions`)."""
    no_positions = isinstance(meta, dict) and meta.get("positions_stored") is False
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
        want = tuple(
            n if s == "N" else (arr.shape[1] if s == "D" and arr.ndim == 2 and arr.shape[1] else s) for s in shape
        )
        if arr.shape != want:
            raise DatasetError(f"{path}: key '{key}': expected shape {want}, found {arr.shape}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all() and not (key == "rand_vec" and no_positions):
            raise DatasetError(f"{path}: key '{key}': expected finite values, found NaN or inf")
        if arr.dtype == np.float32 and arr.size and np.abs(arr).max() > 1e18:  # its square would overflow float32
            raise DatasetError(
                f"{path}: key '{key}': expected |values| <= 1e18 (their squares overflow float32), "
                f"found {np.abs(arr).max():.3g}"
            )
        out[key] = arr
    if n == 0:
        raise DatasetError(f"{path}: key 'observations': expected at least one episode, found 0")
    if np.abs(out["actions"]).max() > 1.0:
        raise DatasetError(
            f"{path}: key 'actions': expected values in [-1, 1], found max |a| = {np.abs(out['actions']).max():.3f}"
        )
    if out["goal_index"].min() < -1 or out["goal_index"].max() >= N_GOALS:
        raise DatasetError(
            f"{path}: key 'goal_index': expected values in [-1, {N_GOALS}) (-1: random goal), found "
            f"[{out['goal_index'].min()}, {out['goal_index'].max()}]"
        )
    return out


def load_datasets(
    data_dir: str, tasks: list[str], quality: str = "near-optimal", benchmark_seed: int | None = None
) -> dict[str, dict]:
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
            raise DatasetError(
                f"{path}: key 'metadata.benchmark_seed': expected {benchmark_seed} (as the other files), found {seed}"
            )
        out[task] = d
    return out


def top_episodes(d: dict, fraction: float) -> dict:
    """A task's best `fraction` of episodes by return (at least one), kept in collection order (filtered BC)."""
    n = len(d["rewards"])
    keep = np.sort(np.argsort(-d["rewards"].sum(1), kind="stable")[: max(1, math.ceil(fraction * n))])
    return {k: (v if k == "metadata" else v[keep]) for k, v in d.items()}


def latest_successful_episodes(d: dict, n: int) -> np.ndarray:
    """Up to n successful episodes of a loaded task dataset, the latest in collection order first (the least
    noisy in a random -> expert progression); returned in file order. For the diagnostic scripts."""
    succeeded = np.flatnonzero(d["success"].any(1))
    return np.sort(succeeded[::-1][:n])


def require_stored_positions(data_dir: str, tasks: list[str]) -> None:
    """For tools that replay data episodes from their stored reset positions (`rand_vec`): one error line
    naming the first file that has none (metadata `positions_stored: false`, e.g. the authors' data
    imported by scripts/import_official_data.py). Reads the metadata only."""
    for task in tasks:
        path = os.path.join(data_dir, f"{task}.npz")
        if read_metadata(path).get("positions_stored") is False:
            raise DatasetError(
                f"{path}: key 'rand_vec': no stored reset positions (metadata positions_stored: false, "
                f"imported data); this tool replays episodes from them and needs data from collect_sac.py"
            )


def data_fingerprint(data: dict[str, dict], quality: str) -> dict:
    """What a checkpoint was trained on: per task the episode count and the reward sum (any change of the
    data, the split or the task list changes it), so a resume on other data stops with one line."""
    return {
        "data_quality": quality,
        **{
            t: [int(d["rewards"].shape[0]), round(float(d["rewards"].sum(dtype=np.float64)), 3)]
            for t, d in data.items()
        },
    }


def dataset_summary(d: dict) -> dict:
    """Episodes, transitions, mean episode return and success rate (success at any step)."""
    return {
        "episodes": int(d["rewards"].shape[0]),
        "transitions": int(d["rewards"].size),
        "mean_return": float(d["rewards"].sum(1).mean()),
        "success_rate": float(d["success"].any(1).mean()),
    }


class CollectionCheckpoint:
    """Resume state of one task's incremental collection (collect_sac.py --resume) under
    `<data-dir>/sac_checkpoints/`.

    The data is written incrementally: every checkpoint appends one chunk file with the episodes
    finished since the previous one (`<task>.chunk-<first>-<end>.npz`, a dataset file of its own),
    then rewrites only the small state file `<task>.pt` (the agent's networks, optimizers, RNG states,
    step). So a 2M-step run writes its data once in all, not once per checkpoint. A kill between the
    two writes leaves a chunk ahead of the state; `restore` drops it and the run redoes those episodes
    bit-exactly.
    """

    def __init__(self, data_dir: str, task: str):
        self.dir, self.task = os.path.join(data_dir, "sac_checkpoints"), task
        self.agent_path = os.path.join(self.dir, f"{task}.pt")

    def chunks(self) -> list[tuple[int, int, str]]:
        """(first episode, end episode, path) of every chunk, in order."""
        if not os.path.isdir(self.dir):
            return []
        out = []
        for name in os.listdir(self.dir):
            if name.startswith(f"{self.task}.chunk-") and name.endswith(".npz"):
                first, end = name[len(self.task) + 7 : -4].split("-")
                out.append((int(first), int(end), os.path.join(self.dir, name)))
        return sorted(out)

    def save(self, state: dict, d: dict, step: int, saved_episodes: int, chunk_meta: dict) -> int:
        """The episodes of `d` finished since `saved_episodes` as a chunk, then `state` (with `global_step`).
        -> the episodes saved now."""
        ep = step // EPISODE_LEN
        if ep > saved_episodes:
            path = os.path.join(self.dir, f"{self.task}.chunk-{saved_episodes:07d}-{ep:07d}.npz")
            save_npz_atomic(path, {k: d[k][saved_episodes:ep] for k in SCHEMA}, chunk_meta)
        save_atomic({**state, "global_step": step}, self.agent_path)
        return ep

    def restore(self, d: dict, version_key: str, version: int, args: dict) -> tuple[int, dict]:
        """Fill `d` with the data up to the saved step, after checking the state's `version_key` and that it was
        made with these `args` values. -> (step, the saved state)."""
        # to the CPU: RNG states must stay CPU ByteTensors; load_state_dict moves the rest to the device
        ck = read_torch_file(self.agent_path, DatasetError, "SAC checkpoint", "; delete it to start the task afresh")
        if not isinstance(ck, dict) or ck.get(version_key) != version:
            found = ck.get(version_key) if isinstance(ck, dict) else type(ck).__name__
            raise DatasetError(
                f"{self.agent_path}: field '{version_key}': expected {version}, found "
                f"{found} (made by another version of collect_sac.py); delete it to start afresh"
            )
        for key, value in args.items():
            if ck["args"][key] != value:
                raise DatasetError(
                    f"{self.agent_path}: field 'args.{key}': expected {value} (this "
                    f"run), found {ck['args'][key]}; resume with the same settings"
                )
        step = int(ck["global_step"])
        done_ep, filled = step // EPISODE_LEN, 0
        for first, end, path in self.chunks():
            if first >= done_ep:  # written after the state file: redone from the state's step
                os.remove(path)
                continue
            if first != filled or end > done_ep:
                raise DatasetError(
                    f"{path}: expected a chunk starting at episode {filled} and ending by "
                    f"{done_ep} (checkpoint step {step}); the checkpoint folder is inconsistent"
                )
            part = load_task_dataset(path)
            for k in SCHEMA:
                d[k][first:end] = part[k]
            filled = end
        if filled != done_ep:
            raise DatasetError(
                f"{self.dir}: chunks hold {filled} episodes, expected {done_ep} for checkpoint step {step}"
            )
        return step, ck

    def remove(self) -> None:
        """The complete file supersedes the checkpoint."""
        for *_, path in self.chunks():
            os.remove(path)
        if os.path.exists(self.agent_path):
            os.remove(self.agent_path)
        if os.path.isdir(self.dir) and not os.listdir(self.dir):
            os.rmdir(self.dir)


# ----------------------------------------------------------------------------------------------
# Training data: all tasks' episodes on one device, windows by vectorised indexing (stages 2, 3, 5)
# ----------------------------------------------------------------------------------------------
def pooled_stats(data: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """State mean / std pooled over all tasks' observations (official code), and the action std."""
    obs = np.concatenate([d["observations"].reshape(-1, d["observations"].shape[-1]) for d in data.values()])
    act = np.concatenate([d["actions"].reshape(-1, d["actions"].shape[-1]) for d in data.values()])
    return (
        torch.as_tensor(obs.mean(0)),
        torch.as_tensor(obs.std(0)).clamp_min(1e-6),
        torch.as_tensor(act.std(0)).clamp_min(1e-6),
    )


class EpisodeData:
    """Episodes of all tasks: obs [E, 501, S] (normalised once), actions [E, 500, A], task id per episode."""

    def __init__(self, data: dict, tasks: list[str], mean: torch.Tensor, std: torch.Tensor, device):
        self.tasks = tasks
        self.obs = torch.cat([torch.as_tensor(data[t]["observations"]) for t in tasks]).to(device)
        self.obs.sub_(mean.to(device)).div_(std.to(device))  # in place: one copy of the observations on the device
        self.act = torch.cat([torch.as_tensor(data[t]["actions"]) for t in tasks]).to(device)
        counts = [data[t]["actions"].shape[0] for t in tasks]
        self.task_of_ep = torch.repeat_interleave(torch.arange(len(tasks)), torch.tensor(counts)).to(device)
        self.ep_offset = torch.tensor([0] + counts[:-1]).cumsum(0).to(device)
        self.ep_count = torch.tensor(counts).to(device)
        self.device = device

    def windows(self, ep: torch.Tensor, t: torch.Tensor, H: int):
        """(episode, start) [B] -> obs [B, H+1, S], actions [B, H, A]."""
        ar = torch.arange(H + 1, device=self.device)
        return self.obs[ep[:, None], t[:, None] + ar], self.act[ep[:, None], t[:, None] + ar[:-1]]

    def sample_per_task(self, per_task: int, H: int, gen: torch.Generator):
        """Algorithm 1: an equal minibatch of windows from every task -> (ep [B], t [B])."""
        n = len(self.tasks)
        task = torch.arange(n, device=self.device).repeat_interleave(per_task)
        u = torch.rand(n * per_task, generator=gen, device=self.device)
        ep = self.ep_offset[task] + (u * self.ep_count[task]).long()
        t = torch.randint(0, EPISODE_LEN - H + 1, (n * per_task,), generator=gen, device=self.device)
        return ep, t


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------
def read_torch_file(path: str, error: type = CheckpointError, what: str = "checkpoint", hint: str = ""):
    """torch.load(weights_only=True) to the CPU; a truncated or foreign file is one line naming it."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated or not a torch file
        first = (str(e).splitlines() or ["empty or truncated file"])[0][:120]
        raise error(f"{path}: unreadable {what} ({type(e).__name__}: {first}){hint}") from None


def load_checkpoint(path: str, kind: str) -> dict:
    """torch.load(weights_only=True) to the CPU, with one-line errors naming the file and the field.

    Always to the CPU: generator states must stay CPU ByteTensors, and load_state_dict moves the
    weights and optimiser state to wherever the model lives (a CPU checkpoint resumes on a GPU).
    """
    if not os.path.exists(path):
        raise CheckpointError(f"{path}: checkpoint not found")
    ck = read_torch_file(path)
    found = ck.get("format_version") if isinstance(ck, dict) else type(ck).__name__
    if isinstance(found, int) and found < CKPT_VERSION:
        raise CheckpointError(
            f"{path}: field 'format_version': {found} is older than this code's {CKPT_VERSION} (an earlier model "
            f"layout); re-train it with this code"
        )
    if found != CKPT_VERSION:
        raise CheckpointError(f"{path}: field 'format_version': expected {CKPT_VERSION}, found {found}")
    if ck.get("kind") != kind:
        raise CheckpointError(f"{path}: field 'kind': expected {kind!r}, found {ck.get('kind')!r}")
    return ck


def require_same_skill_set(policy_ck: dict, policy_path: str, skill_set_id: str | None, skill_path: str) -> None:
    """A GO-Skill policy acts only through the skills it was trained on: its `skill_set_id` must name the skill
    checkpoint's goal encoder + codebook (`skill_set_id`; None for a flat policy)."""
    if policy_ck["skill_set_id"] != skill_set_id:
        raise CheckpointError(
            f"{policy_path}: field 'skill_set_id': expected {skill_set_id} (the skills of {skill_path}), "
            f"found {policy_ck['skill_set_id']}: trained on another skill checkpoint"
        )


def require_obs_dim(skill_ck: dict, skill_path: str, data: dict) -> None:
    """A skill checkpoint is used only on data with the state size it was trained on (`model_args.obs_dim`)."""
    obs_dim = next(iter(data.values()))["observations"].shape[-1]
    if skill_ck["model_args"]["obs_dim"] != obs_dim:
        raise CheckpointError(
            f"{skill_path}: field 'model_args.obs_dim': expected {obs_dim} (the data), "
            f"found {skill_ck['model_args']['obs_dim']}"
        )


def config_from_dict(config_cls, model_args, path: str):
    """A model config (a dataclass) from a checkpoint's `model_args`. A field the checkpoint lacks takes its
    default (a field added since the checkpoint, within its format version: the default is the behaviour before
    the field, the one it was trained with; a changed default bumps CKPT_VERSION); a field the
    config does not know is one error line. Values are not type-checked: one of the wrong kind fails when the
    model is built (`build_from_checkpoint` turns that into one line too)."""
    if not isinstance(model_args, dict):
        raise CheckpointError(f"{path}: field 'model_args': missing or not a dict (not a checkpoint of this code?)")
    unknown = sorted(set(model_args) - {f.name for f in dataclasses.fields(config_cls)})
    if unknown:
        raise CheckpointError(f"{path}: field 'model_args': {', '.join(unknown)} not in {config_cls.__name__}")
    return config_cls(**model_args)


def build_from_checkpoint(cls, ck: dict, path: str) -> torch.nn.Module:
    """Rebuild a model from a checkpoint's `model_args` (its `cls.config_class`) and load its `model` weights,
    with one-line errors."""
    for key in ("model_args", "model"):
        if not isinstance(ck.get(key), dict):
            raise CheckpointError(f"{path}: field '{key}': missing or not a dict (not a checkpoint of this code?)")
    cfg = config_from_dict(cls.config_class, ck["model_args"], path)
    try:
        model = cls(cfg)
    except (TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: field 'model_args': does not fit {cls.__name__} ({e})") from None
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        first = str(e).splitlines()[1].strip() if len(str(e).splitlines()) > 1 else str(e)
        raise CheckpointError(f"{path}: field 'model': weights do not match 'model_args' ({first[:160]})") from None
    return model


def restore_generator(gen: torch.Generator, state: torch.Tensor, path: str) -> None:
    """Resume the batch-sampling generator; a CPU and a CUDA generator have states of different sizes."""
    if state.numel() != gen.get_state().numel():
        raise CheckpointError(
            f"{path}: field 'generator': saved by a run on another device type than this one "
            f"({gen.device.type}); resume on the device it was trained on"
        )
    gen.set_state(state.cpu())


# ----------------------------------------------------------------------------------------------
# Run setup: device, seeds, bf16, logging, progress
# ----------------------------------------------------------------------------------------------
def cuda_asked() -> bool:
    """Was --cuda given on the command line (not just the default `cuda=True`)?"""
    return any(a == "--cuda" or a.startswith("--cuda=") for a in sys.argv[1:])


def pick_device(want_cuda: bool, warn: bool = True):
    """CUDA if asked for and usable, else the CPU; warns of the fallback only when --cuda was given explicitly."""
    if warn and want_cuda and not torch.cuda.is_available() and cuda_asked():
        print("warning: --cuda is on but no usable CUDA device was found; running on the CPU")
    return torch.device("cuda" if want_cuda and torch.cuda.is_available() else "cpu")


def device_line(device: torch.device, precision: str, threads: str | None = None) -> str:
    """The one line every stage prints, as CleanRL does: `device: cpu, 2 threads, fp32` (`bf16 autocast`; a CPU
    or GPU asked for bf16 without native support says `fp32 (no native bf16)`)."""
    if device.type == "cuda":
        where = torch.cuda.get_device_name(device)
    else:
        n = torch.get_num_threads()
        where = f"cpu, {threads or (f'{n} thread' + ('s' if n != 1 else ''))}"
    return f"device: {where}, {precision}"


@functools.cache
def cpuinfo_field(name: str) -> str | None:
    """The first CPU's `name` line of /proc/cpuinfo (Linux), read once per process; None where it cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(name):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (Linux); empty where that cannot be read."""
    return set((cpuinfo_field("flags") or "").split())


def native_bf16(device: torch.device) -> bool:
    """Does this device compute bf16 natively (CUDA compute capability >= 8, or a CPU with AMX / avx512_bf16)?"""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    if not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
        return False
    # oneDNN also says yes on any AVX-512 CPU, where it emulates bf16: there bf16 autocast trained at 0.31-0.60x
    # fp32's speed (docs/results.md), so on Linux also ask for the instructions themselves
    flags = cpu_flags()
    return not flags or bool(flags & {"avx512_bf16", "amx_bf16"})


def device_name(device: torch.device) -> str:
    """The GPU's name, or the CPU's model name from /proc/cpuinfo (else `platform.processor()`)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpuinfo_field("model name") or platform.processor() or "unknown"


def compute_record(args) -> dict:
    """What made a run's numbers besides its args, for its checkpoints and results.json: the effective training
    precision (bf16 autocast on CUDA and on CPUs with AMX / avx512_bf16, else fp32), the device kind and model,
    the kernel level torch dispatches to on a CPU (AVX512, AVX2, ...; two CPUs of one model name can differ), the
    CPU threads and the torch version. bf16 and fp32 CPUs give other digits for the same command, and so do two
    fp32 CPU models (docs/results.md), so scripts/report.py refuses to average runs of different
    precisions and warns when the device models differ."""
    device = torch.device("cuda" if getattr(args, "cuda", False) and torch.cuda.is_available() else "cpu")
    bf16 = getattr(args, "bf16", False) and native_bf16(device)
    return {
        "precision": "bf16" if bf16 else "fp32",
        "device": device.type,
        "device_name": device_name(device),
        "cpu_capability": torch.backends.cpu.get_cpu_capability() if device.type == "cpu" else None,
        "threads": torch.get_num_threads(),
        "torch": str(torch.__version__),  # a plain str: TorchVersion does not load with weights_only=True
    }


def setup(args):
    """Seeds, device and autocast shared by the training stages; prints a one-line device report."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = pick_device(args.cuda)
    if device.type == "cpu":
        # all cores unless OMP_NUM_THREADS says otherwise (on a shared machine, spinning threads are slow)
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 0)) or os.cpu_count() or 1)
    use_bf16 = args.bf16 and native_bf16(device)
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16)
    gen = torch.Generator(device=device)
    gen.manual_seed(args.seed)
    print(device_line(device, "bf16 autocast" if use_bf16 else "fp32" + (" (no native bf16)" if args.bf16 else "")))
    return device, amp, gen


def report_peak_memory(device: torch.device) -> None:
    if device.type == "cuda":
        print(
            f"peak GPU memory: {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB allocated, "
            f"{torch.cuda.max_memory_reserved(device) / 2**30:.2f} GiB reserved"
        )


def check_finite(loss: torch.Tensor, what: str, step: int) -> None:
    """Stop on a non-finite loss with one line (checked at log and save time only: no per-step host sync)."""
    if not torch.isfinite(loss).all():
        raise GoSkillError(
            f"{what}: non-finite loss at iteration {step}; stopped, the last good checkpoint is kept "
            f"(lower --lr, or check the data for extreme values)"
        )


def print_rate(what: str, n: int, t0: float) -> None:
    """'<what>: n iterations in Xs (Y s/iteration)' at the end of a loop of n iterations started at time t0."""
    el = time.time() - t0
    print(f"{what}: {n} iterations in {el:.0f}s ({el / max(1, n):.3f} s/iteration)")


def hyperparameter_table(args) -> str:
    """The run's arguments as the Markdown table TensorBoard shows under TEXT (CleanRL's convention)."""
    return "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())


def make_writer(args, run_name: str):
    """A TensorBoard writer under runs/<run_name> with the hyperparameter table; with `--track` the run is
    mirrored to Weights & Biases (optional: `pip install wandb`; project from WANDB_PROJECT, default go-skill)."""
    from torch.utils.tensorboard import SummaryWriter

    if getattr(args, "track", False):
        try:
            import wandb
        except ImportError:
            raise GoSkillError("--track: the wandb package is not installed (pip install wandb)") from None
        wandb.init(
            project=os.environ.get("WANDB_PROJECT", "go-skill"),
            sync_tensorboard=True,
            config=asdict(args),
            name=run_name,
            save_code=True,
        )
    writer = SummaryWriter(os.path.join("runs", run_name))
    writer.add_text("hyperparameters", hyperparameter_table(args))
    return writer


def progress(iterable=None, total: int | None = None, desc: str = "", enabled: bool = True, **tqdm_kwargs):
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
