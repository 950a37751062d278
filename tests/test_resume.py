"""Resume from the middle of extraction, of enhancement and of policy training is bit-identical (CPU) to
an uninterrupted run: the optimiser, scheduler, batch generator and dropout RNG are all restored.
Each interrupted run stops at a checkpoint and is resumed with the longer schedule, as a killed job is."""

from __future__ import annotations

import shutil

import pytest
import torch
from helpers import POLICY_TINY, TINY, run_stage, with_flag

# k-means at step 10, re-seeding every 10: the interruption points (20, 50) sit on re-seeding boundaries
SKILL = [
    *with_flag(with_flag(TINY, "--kmeans-init-step", "10"), "--reseed-every", "10"),
    "--save-every",
    "10",
    "--log-every",
    "10",
]

pytestmark = pytest.mark.slow  # the whole file (pytest -m "not slow" skips it): training runs


def weights(path) -> dict:
    return torch.load(path, weights_only=True)["model"]


def assert_same_weights(a, b) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    diff = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not diff, f"resumed run differs from the uninterrupted one in {diff[:5]}"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, dataset):
    root = tmp_path_factory.mktemp("uninterrupted")
    run_stage(
        "extract_skills",
        [
            *SKILL,
            "--extract-iters",
            "40",
            "--enhance-iters",
            "20",
            "--data-dir",
            dataset,
            "--output-dir",
            root / "skills",
        ],
        root,
    )
    run_stage(
        "train_policy",
        [
            *POLICY_TINY,
            "--iters",
            "40",
            "--save-every",
            "20",
            "--batch-per-task",
            "4",
            "--data-dir",
            dataset,
            "--skill-checkpoint",
            root / "skills" / "skills_extract.pt",
            "--output-dir",
            root / "policy",
        ],
        root,
    )
    return root


@pytest.mark.parametrize(
    "where, first",
    [
        ("extraction", ["--extract-iters", "20", "--enhance-iters", "0"]),
        ("enhancement", ["--extract-iters", "40", "--enhance-iters", "10"]),
    ],
)
def test_skill_resume_is_bit_identical(tmp_path, dataset, uninterrupted, where, first):
    out = tmp_path / "skills"
    run_stage("extract_skills", [*SKILL, *first, "--data-dir", dataset, "--output-dir", out], tmp_path)
    step = torch.load(out / "skills_last.pt", weights_only=True)["step"]
    assert step == (20 if where == "extraction" else 50)
    proc = run_stage(
        "extract_skills",
        [
            *SKILL,
            "--extract-iters",
            "40",
            "--enhance-iters",
            "20",
            "--resume",
            "--data-dir",
            dataset,
            "--output-dir",
            out,
        ],
        tmp_path,
    )
    assert f"resumed from {out / 'skills_last.pt'} at iteration {step}" in proc.stdout
    assert_same_weights(out / "skills.pt", uninterrupted / "skills" / "skills.pt")
    assert_same_weights(out / "skills_extract.pt", uninterrupted / "skills" / "skills_extract.pt")
    # control: a run that is not resumed but restarted (another seed stream) does differ
    if where == "extraction":
        other = tmp_path / "other"
        run_stage(
            "extract_skills",
            [
                *SKILL,
                "--extract-iters",
                "40",
                "--enhance-iters",
                "20",
                "--seed",
                "2",
                "--data-dir",
                dataset,
                "--output-dir",
                other,
            ],
            tmp_path,
        )
        with pytest.raises(AssertionError):
            assert_same_weights(other / "skills.pt", uninterrupted / "skills" / "skills.pt")


def test_policy_resume_is_bit_identical(tmp_path, dataset, uninterrupted):
    skills = tmp_path / "skills"
    shutil.copytree(uninterrupted / "skills", skills)  # the same skill set (skill_set_id)
    out = tmp_path / "policy"
    base = [
        *POLICY_TINY,
        "--save-every",
        "20",
        "--batch-per-task",
        "4",
        "--data-dir",
        dataset,
        "--skill-checkpoint",
        skills / "skills_extract.pt",
        "--output-dir",
        out,
    ]
    run_stage("train_policy", [*base, "--iters", "20"], tmp_path)
    proc = run_stage("train_policy", [*base, "--iters", "40", "--resume"], tmp_path)
    assert "at iteration 20" in proc.stdout
    assert_same_weights(out / "policy.pt", uninterrupted / "policy" / "policy.pt")


def test_progress_line_counts_the_whole_run_across_save_stretches(monkeypatch, capsys):
    """train_loop trains in stretches between saves: the plain progress line (nohup, cluster logs) must count
    the run's iterations (4/6 after the save at 3), not restart at each stretch (1/3)."""
    from types import SimpleNamespace

    import goskill_utils
    import train_policy as tp

    monkeypatch.setattr(goskill_utils._LogProgress, "EVERY", 0.0)
    monkeypatch.setattr("sys.stderr.isatty", lambda: False)
    monkeypatch.setattr(tp, "policy_step", lambda **kw: (torch.zeros(()), None, None, None))
    args = SimpleNamespace(iters=6, save_every=3, snapshot_every=0, log_every=1)
    model = torch.nn.Linear(1, 1)
    tp.train_loop(args, model, None, None, None, None, None, 0, None, save=lambda step: None)
    lines = [ln.split(" (")[0] for ln in capsys.readouterr().out.splitlines() if "/" in ln.split(" (")[0]]
    assert lines == [f"policy: {k}/6" for k in range(1, 7)]
