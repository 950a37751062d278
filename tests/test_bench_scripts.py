"""The speed scripts run against the current stage code: they build the real training steps
(`build` of scripts/bench_bf16.py, which scripts/bench_speed.py uses too), so a changed signature or a new model flag
breaks them (bench_bf16.py once did, unnoticed). The quick start's size only: the paper's takes minutes."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
from helpers import REPO


@pytest.mark.slow
def test_speed_script_times_every_training_step():
    proc = subprocess.run(
        [sys.executable, "scripts/bench_speed.py", "--compare", "batch", "--rounds", "1", "--steps", "1"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    stages = re.findall(r"^\| (?:[^|]+\| )?(extraction|enhancement|policy) \|((?: [\d.]+x? \|)+)$", proc.stdout, re.M)
    assert [s for s, _ in stages] == ["extraction", "enhancement", "policy"], proc.stdout
    for _, figures in stages:
        values = [float(v.strip().rstrip("x")) for v in figures.strip(" |").split("|")]
        assert all(v > 0 for v in values), proc.stdout
