"""Helpers and constants shared by the test files: `from helpers import ...`.

pytest's default (prepend) import mode puts tests/ on sys.path, so this module is importable from
the test files and tests/conftest.py whatever directory pytest is started from. The session
fixtures built with these (dataset, skills_a, skills_short, policies) are in tests/conftest.py.

The end-to-end tests run a stage as a user runs it, `python <stage>.py ...` in a subprocess with
tiny settings, the working directory a temporary folder (TensorBoard writes `runs/` there), and
assert on what the run wrote.
"""

from __future__ import annotations

import os

# The stage scripts set torch's thread count to the number of cores; on a machine that is busy with
# another job, spinning OpenMP workers make tiny runs ~50x slower. Passive waiting changes no result.
# Set before torch is imported (here or in a stage subprocess, which inherits the environment).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import contextlib
import fcntl
import importlib.util
import io
import json
import random
import runpy
import shutil
import signal
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # the stage scripts, importable (`import collect_sac`)
    sys.path.insert(0, str(REPO))

import goskill_utils as gu  # noqa: E402 (after the sys.path line above)

TIMEOUT = 600  # seconds per subprocess: a hung run fails its test instead of the whole job
TASKS = ["reach-v3", "push-v3"]
EPISODES = 4
OBS_DIM, ACT_DIM = gu.OBS_DIM, gu.ACT_DIM

# the session fixtures' settings (tests/conftest.py): scripted data, two tiny skill runs, tiny policies
COLLECT_ARGS = ["--behavior", "scripted", "--tasks", "reach,push", "--episodes-per-task", str(EPISODES)]
TINY = (
    "--tasks reach,push --n-layers 1 --d-model 32 --n-heads 2 --encoder-hidden 32 --kmeans-init-step 20 "
    "--reseed-every 20 --warmup-steps 10 --batch-per-task 8 --no-cuda"
).split()
SKILLS_A_ARGS = [*TINY, "--extract-iters", "60", "--enhance-iters", "40", "--log-every", "5"]
SKILLS_SHORT_ARGS = [*TINY, "--extract-iters", "40", "--enhance-iters", "0", "--save-every", "20", "--log-every", "10"]
H_DEFAULT, M_DEFAULT = 10, 16  # the skill horizon and codebook size of those runs (extract_skills.py defaults)

POLICY_TINY = (
    "--tasks reach,push --n-layers 1 --d-model 32 --n-heads 2 --context-len 4 --prompt-len 2 --warmup-steps 5 "
    "--log-every 10 --no-cuda"
).split()
POLICY_ARGS = {
    # the GO-Skill policy of the integration run, long enough to see its loss go down
    "go-skill": [*POLICY_TINY, "--policy", "go-skill", "--iters", "150", "--batch-per-task", "8"],
    "prompt-dt": [*POLICY_TINY, "--policy", "prompt-dt", "--iters", "20", "--batch-per-task", "4"],
    "mtdt": [*POLICY_TINY, "--policy", "mtdt", "--iters", "20", "--batch-per-task", "4"],
    "mh-prompt-dt": [*POLICY_TINY, "--policy", "mh-prompt-dt", "--iters", "20", "--batch-per-task", "4"],
    "mh-mtdt": [*POLICY_TINY, "--policy", "mh-mtdt", "--iters", "20", "--batch-per-task", "4"],
    "bc": [*POLICY_TINY, "--policy", "bc", "--iters", "20", "--batch-per-task", "4"],
}


def stage_cmd(script: str, args) -> list[str]:
    """The command line of `python <script>.py args...` (the repository's copy of the stage)."""
    return [sys.executable, str(REPO / f"{script}.py"), *map(str, args)]


def run_stage(script: str, args, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    cwd.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(
        stage_cmd(script, args), cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT, stdin=subprocess.DEVNULL
    )
    if check:
        assert proc.returncode == 0, describe(proc)
    return proc


def run_cli(script: str, args, cwd: Path) -> subprocess.CompletedProcess:
    """`python <script>.py args` run inside the pytest process, for the cases that must end in one error line.

    The file runs as `__main__` (runpy), so it goes through the same `cli(main, Args)` line as on the command
    line, without the ~4 s a new interpreter spends importing torch and MetaWorld. Whatever a run may change
    in this process is put back afterwards: the environment (collect_sac.py sets OMP_NUM_THREADS), the
    working directory, torch's thread count, the global random states and the signal handlers. Each test
    file keeps one case per stage as a real subprocess (`run_stage`), for the real entry point.
    -> a CompletedProcess as `run_stage(..., check=False)` returns it (sys.exit("...") -> code 1, the
    message on stderr, as the interpreter does; an uncaught exception -> code 1 and its traceback).
    """
    cwd.mkdir(parents=True, exist_ok=True)
    cmd = stage_cmd(script, args)
    saved = (
        dict(os.environ), os.getcwd(), sys.argv, list(sys.path), torch.get_num_threads(), torch.get_rng_state(),
        np.random.get_state(), random.getstate(), {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)},
    )  # fmt: skip
    out, err, code = io.StringIO(), io.StringIO(), 0
    try:
        os.chdir(cwd)
        sys.argv = cmd[1:]
        sys.path.insert(0, str(Path(cmd[1]).parent))  # as `python <file>` puts the file's folder first
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(cmd[1], run_name="__main__")
            except SystemExit as e:  # what the interpreter does with it
                code = e.code if e.code is None or isinstance(e.code, int) else 1
                if code == 1 and not isinstance(e.code, int):
                    print(e.code, file=sys.stderr)
            except Exception:
                traceback.print_exc()
                code = 1
    finally:
        env, cwd0, sys.argv, sys.path[:], threads, torch_rng, np_rng, py_rng, handlers = saved
        os.environ.clear()
        os.environ.update(env)
        os.chdir(cwd0)
        torch.set_num_threads(threads)
        torch.set_rng_state(torch_rng)
        np.random.set_state(np_rng)
        random.setstate(py_rng)
        for s, h in handlers.items():
            signal.signal(s, h)
    return subprocess.CompletedProcess(cmd, code or 0, out.getvalue(), err.getvalue())


def describe(proc) -> str:
    return (
        f"{Path(proc.args[1]).name} {' '.join(map(str, proc.args[2:]))} exited {proc.returncode}\n"
        f"--- stdout ---\n{proc.stdout[-4000:]}\n--- stderr ---\n{proc.stderr[-4000:]}"
    )


def assert_one_error_line(proc, *words) -> str:
    """The run failed with exactly one `error: ...` line on stderr (no traceback) naming `words`."""
    assert proc.returncode != 0, describe(proc)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr, describe(proc)
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], describe(proc)
    for w in words:
        assert w in errors[0], f"{w!r} not in {errors[0]!r}"
    return errors[0]


def load_script(name: str):
    """scripts/<name>.py as a module (registered in sys.modules: its dataclasses look their module up there)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def with_flag(args: list, flag: str, value: str) -> list:
    """`args` with the value of `flag` replaced."""
    i = args.index(flag)
    return [*args[: i + 1], value, *args[i + 2 :]]


def no_tmp_files(folder: Path) -> None:
    if folder.exists():
        leftovers = [p.name for p in folder.rglob("*") if ".tmp" in p.name]
        assert not leftovers, f"half-written files left in {folder}: {leftovers}"


def shared(tmp_path_factory, name: str, cmd: list, build) -> Path:
    """`build(folder)` once per pytest session, whichever test asks first; later ones reuse it. Under
    pytest-xdist (`-n 2`) the workers share one folder above their own temporary folders, so a build is made
    once, by the first worker that needs it, and the other waits for it (the lock).

    The folder records the command it was built with; a request with another command fails
    instead of silently testing something else.
    """
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "goskill_shared"
    root.mkdir(exist_ok=True)
    folder = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (root / f"{name}.failed").exists():
            pytest.fail(f"shared build {name!r} failed earlier:\n{(root / f'{name}.failed').read_text()}")
        if (root / f"{name}.done").exists():
            recorded = json.loads((root / f"{name}.done").read_text())
            assert recorded == [str(c) for c in cmd], f"shared build {name!r}: built with {recorded}, wanted {cmd}"
            return folder
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
        try:
            build(folder)
        except BaseException as e:
            (root / f"{name}.failed").write_text(str(e)[-6000:])
            raise
        (root / f"{name}.done").write_text(json.dumps([str(c) for c in cmd]))
    return folder


def save_proc(folder: Path, proc) -> None:
    (folder / "stdout.txt").write_text(proc.stdout)
    (folder / "stderr.txt").write_text(proc.stderr)
    (folder / "args.json").write_text(json.dumps([str(a) for a in proc.args]))


def saved_proc(folder: Path) -> subprocess.CompletedProcess:
    """The (successful) run that `save_proc` saved in `folder`, as `run_stage` returned it."""
    args = json.loads((folder / "args.json").read_text())
    return subprocess.CompletedProcess(
        args, 0, (folder / "stdout.txt").read_text(), (folder / "stderr.txt").read_text()
    )


def tb_events(run_dir: Path, tag: str, required: bool = True) -> list:
    """The events (.step, .value) of a TensorBoard scalar in one run folder ([] if absent and not required)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    ea.Reload()
    if tag not in ea.Tags()["scalars"]:
        assert not required, f"{tag} not logged in {run_dir}: {ea.Tags()['scalars']}"
        return []
    return ea.Scalars(tag)


def tb_scalars(cwd: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of a TensorBoard scalar over every run under cwd/runs, sorted by step."""
    out = [(e.step, e.value) for run in sorted((cwd / "runs").iterdir()) for e in tb_events(run, tag, False)]
    assert out, f"no TensorBoard scalar {tag!r} under {cwd / 'runs'}"
    return sorted(out)


# ----------------------------------------------------------------------------------------------
# tiny models and random data for the unit tests
# ----------------------------------------------------------------------------------------------
def random_episodes(rng, n_ep: int, reward_high: float | None = None) -> dict:
    """n_ep random episodes of one task: observations [n_ep, 501, S], actions [n_ep, 500, A] uniform in
    [-1, 1], and rewards uniform in [0, reward_high] if it is given; drawn from `rng` in that order."""
    d = {
        "observations": rng.normal(size=(n_ep, gu.EPISODE_LEN + 1, OBS_DIM)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n_ep, gu.EPISODE_LEN, ACT_DIM)).astype(np.float32),
    }
    if reward_high is not None:
        d["rewards"] = rng.uniform(0, reward_high, (n_ep, gu.EPISODE_LEN)).astype(np.float32)
    return d


def tiny_skill_config(**kw):
    """A tiny SkillModelConfig (1 layer x 16, encoder 16, H 5, 8 codes x 16; the gradient codebook, separate
    embeddings, no input LayerNorm, PyTorch's init: the layout these unit tests were written against); keyword
    arguments override its fields."""
    import extract_skills as es

    tiny = dict(horizon=5, n_skills=8, skill_dim=16, n_layers=1, n_heads=2, d_model=16, encoder_hidden=16)
    tiny |= dict(codebook="grad", decoder_embedding="separate", decoder_input_ln=False, init="torch")
    return es.SkillModelConfig(**{**tiny, **kw})


def tiny_skill_model(seed: int = 0, codebook_std: float = 0.5, **kw):
    """A tiny SkillModel (1 layer x 32, H 5, 8 codes x 16), the codebook drawn N(0, codebook_std^2) so that
    windows pick different codes; keyword arguments override the config's fields."""
    import extract_skills as es

    torch.manual_seed(seed)
    model = es.SkillModel(tiny_skill_config(**{**dict(d_model=32, dropout=0.0, encoder_hidden=32), **kw}))
    with torch.no_grad():
        model.vq.codebook.normal_(0, codebook_std)
    return model


def tiny_policy(**kw):
    """A tiny SeqPolicy (1 layer x 16, 2 heads; a DT over actions unless told otherwise; the prompt inside the
    input LayerNorm, PyTorch's init: the layout these unit tests were written against); keyword arguments
    override the PolicyConfig's fields."""
    import train_policy as tp

    tiny = dict(n_layers=1, n_heads=2, d_model=16, dropout=0.1, prompt_layernorm=True, init="torch")
    return tp.SeqPolicy(tp.PolicyConfig(**{**tiny, **kw}))
