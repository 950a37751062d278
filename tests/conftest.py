"""Shared test setup: the repository's stage scripts importable (`import collect_sac`) whatever
directory pytest is started from (tests/helpers.py puts the repository on sys.path), and the
session fixtures that every test file reuses.

Session fixtures: the tiny scripted dataset -> the tiny skill-model runs -> the tiny policies,
each stage a subprocess run once per pytest session (see `helpers.shared`).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers import COLLECT_ARGS, POLICY_ARGS, SKILLS_A_ARGS, SKILLS_SHORT_ARGS, run_stage, save_proc, shared


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """Scripted reach + push, 4 episodes each (noise std 1 -> 0): `<folder>/data/<task>.npz`."""

    def build(folder):
        save_proc(folder, run_stage("collect_sac", [*COLLECT_ARGS, "--data-dir", folder / "data"], folder))

    return shared(tmp_path_factory, "data", COLLECT_ARGS, build) / "data"


def _skill_run(tmp_path_factory, dataset, name, args) -> SimpleNamespace:
    def build(folder):
        save_proc(
            folder, run_stage("extract_skills", [*args, "--data-dir", dataset, "--output-dir", folder / "out"], folder)
        )

    folder = shared(tmp_path_factory, name, args, build)
    return SimpleNamespace(cwd=folder, out=folder / "out", stdout=(folder / "stdout.txt").read_text())


@pytest.fixture(scope="session")
def skills_a(tmp_path_factory, dataset) -> SimpleNamespace:
    """The tiny skill model: 60 extraction + 40 enhancement iterations; outputs in `<folder>/out`."""
    return _skill_run(tmp_path_factory, dataset, "skills_a", SKILLS_A_ARGS)


@pytest.fixture(scope="session")
def skills_short(tmp_path_factory, dataset) -> SimpleNamespace:
    """Another skill set (another skill_set_id): 40 extraction iterations, no enhancement,
    `skills_last.pt` every 20."""
    return _skill_run(tmp_path_factory, dataset, "skills_short", SKILLS_SHORT_ARGS)


@pytest.fixture(scope="session")
def policies(tmp_path_factory, dataset, skills_a):
    """policies(kind) -> the folder of a tiny train_policy.py run (built on first use);
    the go-skill policy is trained on skills_a's `skills_extract.pt`."""

    def get(kind: str) -> SimpleNamespace:
        def build(folder):
            extra = ["--skill-checkpoint", skills_a.out / "skills_extract.pt"] if kind == "go-skill" else []
            save_proc(
                folder,
                run_stage(
                    "train_policy",
                    [*POLICY_ARGS[kind], *extra, "--data-dir", dataset, "--output-dir", folder / "out"],
                    folder,
                ),
            )

        folder = shared(tmp_path_factory, f"policy_{kind}", POLICY_ARGS[kind], build)
        return SimpleNamespace(
            cwd=folder,
            out=folder / "out",
            path=folder / "out" / "policy.pt",
            stdout=(folder / "stdout.txt").read_text(),
        )

    return get


HEAVY = {"dataset", "skills_a", "skills_short", "policies", "pretrained", "heldout", "finetuned", "scratch", "scripted"}


def pytest_collection_modifyitems(items):
    """Order for `-n 2`: one test that needs the longest chain of shared builds (data -> skills -> policy) first,
    then the tests that need no shared build, then the rest (in file order). Each worker takes the next tests
    in turn, so one worker starts the builds while the other runs the unit tests instead of waiting for them.
    Every test runs either way; the order changes no result (the tests share nothing else)."""

    def rank(item) -> int:
        needs = set(getattr(item, "fixturenames", ()))
        return 1 if not needs & HEAVY else 2

    items.sort(key=rank)
    first = next((i for i, it in enumerate(items) if "policies" in getattr(it, "fixturenames", ())), None)
    if first is not None:
        items.insert(0, items.pop(first))
