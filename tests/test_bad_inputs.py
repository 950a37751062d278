"""Bad input, as a user gives it: every case ends in one `error:` line that names the flag or the file,
a non-zero exit, no traceback, and nothing written or overwritten. Argument checks run before any data
is loaded, so these cases are fast: most run in this process (`helpers.run_cli`, the stage file as
`__main__`); one per stage runs as a subprocess (SUBPROCESS_CASES), the real command line."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from helpers import (
    COLLECT_ARGS,
    POLICY_ARGS,
    TINY,
    assert_one_error_line,
    no_tmp_files,
    run_cli,
    run_stage,
    with_flag,
)

import goskill_utils as gu

SKILL = [*TINY, "--extract-iters", "60", "--enhance-iters", "40"]
POLICY = POLICY_ARGS["go-skill"]

ARG_CASES = {
    # name: (stage, args, words the error line must contain)
    "extract-iters-0": ("extract_skills", with_flag(SKILL, "--extract-iters", "0"), ["--extract-iters 0", ">= 1"]),
    "enhance-iters-negative": ("extract_skills", with_flag(SKILL, "--enhance-iters", "-5"), ["--enhance-iters -5"]),
    "n-skills-1": ("extract_skills", [*SKILL, "--n-skills", "1"], ["--n-skills 1", "at least 2"]),
    "n-skills-0": ("extract_skills", [*SKILL, "--n-skills", "0"], ["--n-skills 0"]),
    "n-heads-0": ("extract_skills", with_flag(SKILL, "--n-heads", "0"), ["--n-heads 0"]),
    "save-every-0": ("extract_skills", [*SKILL, "--save-every", "0"], ["--save-every 0"]),
    "skill-batch-0": ("extract_skills", with_flag(SKILL, "--batch-per-task", "0"), ["--batch-per-task 0"]),
    "kmeans-past-extraction": (
        "extract_skills",
        with_flag(SKILL, "--kmeans-init-step", "60"),
        ["--kmeans-init-step 60", "never fitted"],
    ),
    "positions-before-ln-timestep": (
        "extract_skills",
        [*SKILL, "--positions-before-ln", "--decoder-positions", "timestep"],
        ["--positions-before-ln", "--decoder-positions token"],
    ),
    "skill-d-model-heads": ("extract_skills", with_flag(SKILL, "--d-model", "31"), ["--d-model 31", "--n-heads 2"]),
    "skill-resume-nothing": ("extract_skills", [*SKILL, "--resume"], ["skills_last.pt", "--resume", "not found"]),
    "policy-iters-0": ("train_policy", with_flag(POLICY, "--iters", "0"), ["--iters 0"]),
    "policy-iters-negative": ("train_policy", with_flag(POLICY, "--iters", "-3"), ["--iters -3"]),
    "policy-batch-0": ("train_policy", with_flag(POLICY, "--batch-per-task", "0"), ["--batch-per-task 0"]),
    "policy-save-every-negative": ("train_policy", [*POLICY, "--save-every", "-1"], ["--save-every -1"]),
    "policy-warmup-past-iters": (
        "train_policy",
        with_flag(POLICY, "--warmup-steps", "150"),
        ["--warmup-steps 150", "--iters 150"],
    ),
    "policy-resume-nothing": ("train_policy", [*POLICY, "--resume"], ["policy_last.pt", "not found"]),
    "collect-episodes-negative": (
        "collect_sac",
        with_flag(COLLECT_ARGS, "--episodes-per-task", "-1"),
        ["--episodes-per-task -1"],
    ),
    "collect-workers-0": ("collect_sac", [*COLLECT_ARGS, "--num-workers", "0"], ["--num-workers 0"]),
    "evaluate-episodes-0": ("evaluate", ["--episodes-per-task", "0", "--no-cuda"], ["--episodes-per-task 0"]),
}
SUBPROCESS_CASES = {"extract-iters-0", "policy-iters-0", "collect-workers-0", "evaluate-episodes-0"}


@pytest.mark.parametrize("name", list(ARG_CASES))
def test_bad_argument_is_one_line_and_writes_nothing(name, tmp_path, dataset):
    stage, args, words = ARG_CASES[name]
    out = tmp_path / "out"
    extra = {"collect_sac": ["--data-dir", out], "evaluate": ["--output-dir", out]}.get(
        stage, ["--data-dir", dataset, "--output-dir", out]
    )
    cwd = tmp_path / "cwd"
    run = run_stage if name in SUBPROCESS_CASES else run_cli
    proc = run(stage, [*args, *extra], cwd, **({"check": False} if run is run_stage else {}))
    assert_one_error_line(proc, *words)
    assert len([ln for ln in proc.stderr.splitlines() + proc.stdout.splitlines() if ln.strip()]) <= 3
    assert not out.exists() or not any(out.iterdir()), f"{name}: wrote {list(out.iterdir())}"


def test_output_dir_that_is_a_file_stops_before_training(tmp_path, dataset):
    out = tmp_path / "taken"
    out.write_text("not a folder")
    proc = run_cli("extract_skills", [*SKILL, "--data-dir", dataset, "--output-dir", out], tmp_path)
    assert_one_error_line(proc, str(out), "not writable")
    assert "extraction:" not in proc.stdout  # stopped before any training
    assert out.read_text() == "not a folder"


@pytest.mark.slow
def test_skill_resume_on_other_data_or_a_shorter_schedule_is_refused(tmp_path, dataset, skills_short):
    out = tmp_path / "out"
    shutil.copytree(skills_short.out, out)
    before = (out / "skills_last.pt").read_bytes()
    base = [
        "--tasks",
        "reach,push",
        *TINY[2:],
        "--save-every",
        "20",
        "--data-dir",
        dataset,
        "--output-dir",
        out,
        "--resume",
    ]
    other = run_cli(
        "extract_skills",
        [*base, "--extract-iters", "60", "--enhance-iters", "0", "--data-quality", "sub-optimal"],
        tmp_path,
    )
    assert_one_error_line(other, "skills_last.pt", "data_fingerprint")
    shorter = run_cli(
        "extract_skills",
        [*base, "--extract-iters", "30", "--enhance-iters", "10", "--kmeans-init-step", "10", "--reseed-every", "10"],
        tmp_path,
    )
    assert_one_error_line(shorter, "skills_last.pt", "never rewound")
    assert (out / "skills_last.pt").read_bytes() == before
    no_tmp_files(out)


@pytest.mark.slow
def test_policy_resume_against_another_skill_set_is_refused(tmp_path, dataset, policies, skills_short):
    pol = policies("go-skill")
    out = tmp_path / "out"
    shutil.copytree(pol.out, out)
    before = (out / "policy_last.pt").read_bytes()
    proc = run_cli(
        "train_policy",
        [
            *with_flag(POLICY, "--iters", "200"),
            "--resume",
            "--data-dir",
            dataset,
            "--skill-checkpoint",
            skills_short.out / "skills_extract.pt",
            "--output-dir",
            out,
        ],
        tmp_path,
    )
    assert_one_error_line(proc, "policy_last.pt", "skill_set_id")
    assert proc.stdout.strip() == ""  # refused before any work: no device line, no labelling, no sizes
    assert (out / "policy_last.pt").read_bytes() == before


def test_observations_whose_square_overflows_are_refused(tmp_path, dataset):

    data = tmp_path / "data"
    data.mkdir()
    for task in ("reach-v3", "push-v3"):
        with np.load(dataset / f"{task}.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "metadata"}
            meta = __import__("json").loads(str(z["metadata"]))
        if task == "push-v3":
            arrays["observations"][0, 3, 5] = 3e38  # finite, at the float32 limit
        gu.save_npz_atomic(str(data / f"{task}.npz"), arrays, meta)
    proc = run_cli("extract_skills", [*SKILL, "--data-dir", data, "--output-dir", tmp_path / "out"], tmp_path)
    assert_one_error_line(proc, "push-v3.npz", "'observations'", "overflow")


@pytest.mark.parametrize("fault", ["no-model-args", "weights-mismatch", "zero-byte"])
def test_broken_policy_checkpoint_is_one_line(tmp_path, skills_a, policies, fault):
    import torch

    pol = policies("go-skill")
    bad = tmp_path / "policy.pt"
    if fault == "zero-byte":
        bad.write_bytes(b"")
    else:
        ck = torch.load(pol.path, weights_only=True)
        if fault == "no-model-args":
            del ck["model_args"]
        else:
            ck["model_args"] = {**ck["model_args"], "d_model": 64}
        torch.save(ck, bad)
    out = tmp_path / "results"
    proc = run_cli(
        "evaluate",
        [
            "--skill-checkpoint",
            skills_a.out / "skills.pt",
            "--policy-checkpoint",
            bad,
            "--episodes-per-task",
            "1",
            "--output-dir",
            out,
            "--no-cuda",
        ],
        tmp_path,
    )
    words = {
        "no-model-args": ["'model_args'", "missing"],
        "weights-mismatch": ["'model'", "do not match"],
        "zero-byte": ["unreadable checkpoint"],
    }[fault]
    assert_one_error_line(proc, str(bad), *words)
    assert not (out / "results.json").exists()


def test_aggregate_with_a_malformed_task_entry_is_one_line(tmp_path):
    import json

    good = {
        "tasks": {"reach-v3": {"success_rate": 1.0, "mean_return": 10.0, "episodes": 5}},
        "mean_success_rate": 1.0,
        "mean_return": 10.0,
    }
    bad = {**good, "tasks": {"reach-v3": {"success_rate": 1.0}}}
    (tmp_path / "a.json").write_text(json.dumps(good))
    (tmp_path / "b.json").write_text(json.dumps(bad))
    proc = run_cli(
        "evaluate",
        ["--aggregate", tmp_path / "a.json", tmp_path / "b.json", "--output-dir", tmp_path / "agg"],
        tmp_path,
    )
    assert_one_error_line(proc, "b.json", "tasks.reach-v3.mean_return")
    assert not (tmp_path / "agg" / "results.json").exists()


def one_task_results(compute: dict) -> dict:
    """A results.json of one task and the given `compute` records, for the --aggregate checks."""
    return {
        "tasks": {"reach-v3": {"success_rate": 1.0, "mean_return": 10.0, "episodes": 5}},
        "mean_success_rate": 1.0,
        "mean_return": 10.0,
        "compute": compute,
    }


def test_aggregate_refuses_runs_of_two_training_precisions(tmp_path):
    import json

    def run(precision):
        c = None if precision is None else {"precision": precision, "device": "cpu", "threads": 1, "torch": "x"}
        return one_task_results({"policy": c, "skill_model": c})

    for name, p in (("a", "bf16"), ("b", "fp32"), ("c", None), ("d", "fp32")):
        (tmp_path / f"{name}.json").write_text(json.dumps(run(p)))
    proc = run_cli(
        "evaluate",
        ["--aggregate", tmp_path / "a.json", tmp_path / "b.json", "--output-dir", tmp_path / "agg"],
        tmp_path,
    )
    assert_one_error_line(proc, "compute.precision", "bf16: " + str(tmp_path / "a.json"), str(tmp_path / "b.json"))
    assert not (tmp_path / "agg" / "results.json").exists()
    # one precision (a run written before the record counts as unknown, not as a second kind): aggregated
    proc = run_cli(
        "evaluate",
        [
            "--aggregate",
            tmp_path / "b.json",
            tmp_path / "c.json",
            tmp_path / "d.json",
            "--output-dir",
            tmp_path / "agg",
        ],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "agg" / "results.json").read_text())["precision"] == "fp32"


def test_aggregate_warns_when_runs_come_from_two_device_models(tmp_path):
    import json

    def run(name):
        c = {"precision": "fp32", "device": "cpu", "threads": 1, "torch": "x"}
        return one_task_results({"policy": c if name is None else dict(c, device_name=name), "skill_model": None})

    for f, name in (("a", "CPU A"), ("b", "CPU A"), ("c", None), ("d", "CPU B")):
        (tmp_path / f"{f}.json").write_text(json.dumps(run(name)))
    agg = tmp_path / "agg" / "results.json"
    files = [tmp_path / f"{f}.json" for f in "abc"]
    proc = run_cli("evaluate", ["--aggregate", *files, "--output-dir", tmp_path / "agg"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "device models" not in proc.stdout + proc.stderr  # one model (and a run from before the record)
    assert json.loads(agg.read_text())["device_names"] == ["CPU A"]
    proc = run_cli("evaluate", ["--aggregate", *files, tmp_path / "d.json", "--output-dir", tmp_path / "agg"], tmp_path)
    assert proc.returncode == 0, proc.stderr  # aggregated (one precision), with a warning that names both
    assert "2 device models (CPU A; CPU B)" in proc.stdout + proc.stderr
    assert json.loads(agg.read_text())["device_names"] == ["CPU A", "CPU B"]
    # one model name, two kernel levels (recorded as compute.cpu_capability): warned too
    e = run("CPU A")
    e["compute"]["policy"]["cpu_capability"] = "AVX2"
    (tmp_path / "e.json").write_text(json.dumps(e))
    proc = run_cli("evaluate", ["--aggregate", *files, tmp_path / "e.json", "--output-dir", tmp_path / "agg"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "2 device models (CPU A; CPU A (AVX2))" in proc.stdout + proc.stderr


@pytest.mark.slow
def test_truncated_sac_resume_checkpoint_is_one_line(tmp_path):
    ck_dir = tmp_path / "data" / "sac_checkpoints"
    ck_dir.mkdir(parents=True)
    (ck_dir / "reach-v3.pt").write_bytes(b"PK\x03\x04 truncated")
    proc = run_cli(
        "collect_sac",
        ["--tasks", "reach", "--total-timesteps", "1000", "--resume", "--data-dir", tmp_path / "data"],
        tmp_path,
    )
    assert_one_error_line(proc, "reach-v3.pt", "unreadable SAC checkpoint")
    assert not (tmp_path / "data" / "reach-v3.npz").exists()


def test_plain_npy_under_a_dataset_name_is_one_line(tmp_path):

    path = tmp_path / "reach-v3.npz"
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(gu.DatasetError, match=r"reach-v3\.npz: not an \.npz archive"):
        gu.load_task_dataset(str(path))


# ----------------------------------------------------------------------------------------------
# every checkpoint loader refuses the other kind: a skill model where a policy belongs and back
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "case",
    [
        "evaluate-skill-is-policy",
        "evaluate-policy-is-skill",
        "train-policy-skill-is-policy",
        "finetune-policy-is-skill",
    ],
)
def test_every_loader_refuses_the_other_checkpoint_kind(case, skills_a, policies, dataset, tmp_path):
    skill, policy = skills_a.out / "skills.pt", policies("go-skill").path
    out = tmp_path / "out"
    stage, args, bad, expected = {
        "evaluate-skill-is-policy": (
            "evaluate",
            ["--skill-checkpoint", policy, "--policy-checkpoint", policy],
            policy,
            "skill_model",
        ),
        "evaluate-policy-is-skill": (
            "evaluate",
            ["--skill-checkpoint", skill, "--policy-checkpoint", skill],
            skill,
            "policy",
        ),
        "train-policy-skill-is-policy": (
            "train_policy",
            [*POLICY, "--data-dir", dataset, "--skill-checkpoint", policy],
            policy,
            "skill_model",
        ),
        "finetune-policy-is-skill": (
            "finetune_ml45",
            ["--skill-checkpoint", skill, "--policy-checkpoint", skill, "--data-dir", dataset, "--tasks", "reach"],
            skill,
            "policy",
        ),
    }[case]
    proc = run_cli(stage, [*args, "--output-dir", out, "--no-cuda"], tmp_path)
    assert_one_error_line(proc, str(bad), "field 'kind'", f"expected '{expected}'")
    assert not out.exists() or not any(out.iterdir())
    no_tmp_files(out)


def test_skills_of_another_state_size_are_refused():
    # the data's schema fixes 39 state features, so only a checkpoint made for other states (a fork's, another
    # MetaWorld's) trips this check of train_policy.prepare and finetune_ml45.check_inputs: by hand
    data = {"reach-v3": {"observations": np.zeros((2, 501, 39), np.float32)}}
    gu.require_obs_dim({"model_args": {"obs_dim": 39}}, "skills.pt", data)
    with pytest.raises(
        gu.CheckpointError, match=r"skills.pt: field 'model_args.obs_dim': expected 39 \(the data\), found 40"
    ):
        gu.require_obs_dim({"model_args": {"obs_dim": 40}}, "skills.pt", data)


def test_cuda_fallback_warns_only_when_cuda_was_asked_for(monkeypatch, capsys):
    """The default `cuda=True` falls back to the CPU quietly; an explicit --cuda says so, in one line."""
    monkeypatch.setattr(gu.torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(gu.sys, "argv", ["train_policy.py", "--iters", "5"])
    assert gu.pick_device(True).type == "cpu" and capsys.readouterr().out == ""
    monkeypatch.setattr(gu.sys, "argv", ["train_policy.py", "--cuda"])
    assert gu.pick_device(True).type == "cpu"
    assert capsys.readouterr().out.count("warning: --cuda is on but no usable CUDA device") == 1
    assert gu.device_line(gu.torch.device("cpu"), "fp32").startswith("device: cpu, ")


def test_policy_class_named_by_a_checkpoint_is_checked():
    """A policy checkpoint names the module and class of its policy (the baselines' too, imported by name); one
    that names nothing importable, or something that is not a policy, is one line naming the file."""
    import train_policy as tp

    for module, name in (("no_such_module_here", "Policy"), ("os", "path"), ("train_policy", "Nope"), (None, None)):
        with pytest.raises(gu.CheckpointError) as e:
            tp.policy_class({"policy_module": module, "policy_class": name}, "p.pt")
        assert str(e.value).startswith("p.pt: field 'policy_") and "\n" not in str(e.value)
    harmodt = tp.policy_class({"policy_module": "baselines.harmodt", "policy_class": "Policy"}, "p.pt")
    assert harmodt.__module__ == "baselines.harmodt" and harmodt.config_class.__name__ == "HarmoConfig"
