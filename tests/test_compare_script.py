"""scripts/compare.sh, the equal-budget comparison every results table comes from, run with a stand-in
interpreter (PY) that records each stage command and writes the files the stage would write: the budget
accounting (GO-Skill's 30 % extraction, then policy + decoder steps; the strict equal-steps variant; the
converged floors) and the flags each method passes are checked without training anything. A slip in the
method table changes a table's meaning silently, so these are the easy-to-get-wrong pieces."""

from __future__ import annotations

import os
import shlex
import subprocess

from helpers import REPO

# Records "<script> <args>" per call; creates the outputs the next step of compare.sh looks for.
FAKE_PY = r"""#!/usr/bin/env bash
echo "$*" >> "$CALLS"
script=$1; out=""; prev=""
for a in "$@"; do [ "$prev" = --output-dir ] && out=$a; prev=$a; done
case $script in
  extract_skills.py) mkdir -p "$out" && touch "$out/skills_extract.pt" "$out/skills.pt" ;;
  train_policy.py|baselines/*) mkdir -p "$out" && touch "$out/policy.pt" ;;
  evaluate.py) mkdir -p "$out" && echo '{}' > "$out/results.json" ;;
esac
"""


def run_compare(tmp_path, methods, seeds=("1",), **env):
    fake = tmp_path / "fakepy"
    fake.write_text(FAKE_PY)
    fake.chmod(0o755)
    calls = tmp_path / "calls.txt"
    calls.touch()
    environ = {**os.environ, "PY": str(fake), "CALLS": str(calls), "DATA": str(tmp_path / "data"),
               "OUT": str(tmp_path / "out"), "METHODS": methods, **env}  # fmt: skip
    proc = subprocess.run(["bash", "scripts/compare.sh", *seeds], cwd=REPO, env=environ, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [shlex.split(line) for line in calls.read_text().splitlines()]


def flag(argv, name):
    """The value a flag takes: its last occurrence (a later flag overrides, as tyro parses)."""
    return argv[len(argv) - 1 - argv[::-1].index(name) + 1]


def by_script(calls, script):
    return [c for c in calls if c[0] == script]


def by_method(calls, *scripts):
    """{method: argv} of the calls of these scripts (OUT/ck/<quality>/<method>/s<seed> is the output dir)."""
    return {flag(c, "--output-dir").split("/")[-2]: c for c in calls if c[0] in scripts}


def test_go_skill_budget_is_counted_the_papers_way(tmp_path):
    calls = run_compare(tmp_path, "go-skill go-skill-equal-steps", ITERS="2000")
    extract, policy = by_method(calls, "extract_skills.py"), by_method(calls, "train_policy.py")
    # App. B: t_e = 30 % extraction, then every remaining iteration is one policy + one decoder step
    assert (flag(extract["go-skill"], "--extract-iters"), flag(extract["go-skill"], "--enhance-iters")) == (
        "600",
        "1400",
    )
    assert flag(extract["go-skill"], "--kmeans-init-step") == "100"
    assert flag(policy["go-skill"], "--iters") == "1400"
    assert flag(policy["go-skill"], "--skill-checkpoint").endswith("go-skill/s1/skills_extract.pt")
    # the strict equal-gradient-step budget: 25 % + 25 % + 50 %
    eq = extract["go-skill-equal-steps"]
    assert (flag(eq, "--extract-iters"), flag(eq, "--enhance-iters")) == ("500", "500")
    assert flag(policy["go-skill-equal-steps"], "--iters") == "1000"
    evals = by_script(calls, "evaluate.py")
    assert len(evals) == 2 and all("--skill-checkpoint" in c and flag(c, "--seed") == "1" for c in evals)


def test_baselines_get_their_budget_and_flags(tmp_path):
    methods = "prompt-dt prompt-dt-first-policy mtdt-first-policy bc bc-floor filtered-bc harmodt harmodt-x10"
    calls = run_compare(tmp_path, methods, ITERS="300")
    train = by_method(calls, "train_policy.py", "baselines/harmodt.py")
    assert set(train) == set(methods.split())
    for m in ("prompt-dt", "prompt-dt-first-policy", "mtdt-first-policy", "bc", "harmodt"):
        assert flag(train[m], "--iters") == "300", m  # ITERS policy steps for every flat method
    assert flag(train["prompt-dt-first-policy"], "--policy") == "prompt-dt"
    assert flag(train["mtdt-first-policy"], "--policy") == "mtdt"
    for m in ("prompt-dt-first-policy", "mtdt-first-policy"):
        assert "--prompt-layernorm" in train[m] and flag(train[m], "--init") == "torch", m
    assert "--prompt-layernorm" not in train["prompt-dt"] and "--init" not in train["prompt-dt"]
    for m in ("bc-floor", "filtered-bc"):  # converged whatever ITERS
        assert flag(train[m], "--policy") == "bc" and flag(train[m], "--iters") == "10000", m
    assert flag(train["filtered-bc"], "--top-fraction") == "0.1" and "--top-fraction" not in train["bc-floor"]
    # HarmoDT: one task per iteration, ITERS or 10 x ITERS of them, warm-up 1 % and 100 mask updates of k_max 200
    for m, iters in (("harmodt", 300), ("harmodt-x10", 3000)):
        got = [flag(train[m], f) for f in ("--iters", "--warmup-steps", "--mask-interval", "--mask-changes-max")]
        assert got == [str(iters), str(iters // 100), str(iters // 100), "200"], (m, got)
    assert len(by_script(calls, "evaluate.py")) == len(train)


def test_single_swaps_and_mtdiff_flags(tmp_path):
    """#56's single swaps each change one flag on top of the defaults; MTDiff-P keeps the stage's official batch,
    no warm-up and its default sampler."""
    methods = "go-skill positions-before-ln windows-past-end enhance-continue kmeans-at-0 mtdiff-p"
    calls = run_compare(tmp_path, methods, ITERS="2000")
    extract, policy = by_method(calls, "extract_skills.py"), by_method(calls, "train_policy.py")
    base_x, base_p = extract["go-skill"], policy["go-skill"]
    strip = lambda argv: [a for a in argv if "/" not in a]  # without the per-run paths
    assert set(strip(extract["positions-before-ln"])) - set(strip(base_x)) == {"--positions-before-ln"}
    assert strip(policy["positions-before-ln"]) == strip(base_p)
    assert set(strip(policy["windows-past-end"])) - set(strip(base_p)) == {"--windows-past-end"}
    assert strip(extract["windows-past-end"]) == strip(base_x)
    assert set(strip(extract["enhance-continue"])) - set(strip(base_x)) == {"--enhance-optimizer", "continue"}
    assert strip(policy["enhance-continue"]) == strip(base_p)
    assert flag(extract["kmeans-at-0"], "--kmeans-init-step") == "0"
    md = by_method(calls, "baselines/mtdiff_p.py")["mtdiff-p"]
    assert "--batch-per-task" not in md and "--eval-denoise-steps" not in md  # the stage's defaults: 32, DDIM-10
    assert flag(md, "--warmup-steps") == "0" and flag(md, "--iters") == "2000"
    assert (flag(md, "--context-len"), flag(md, "--prompt-len")) == ("2", "20")


def test_parity_methods_evaluate_both_prompt_rules(tmp_path):
    """#56.2: go-skill-top4 is GO-Skill with the authors' prompt pool of 4, evaluated on the same seed under
    both prompt rules, the authors' (per-task) last, into the run's folder; the authors' code does both too."""
    official = tmp_path / "official"
    official.mkdir()
    calls = run_compare(tmp_path, "go-skill go-skill-top4 official-go-skill", OFFICIAL_DIR=str(official))
    policy = by_method(calls, "train_policy.py")
    strip = lambda argv: [a for a in argv if "/" not in a]  # without the per-run paths
    top4 = strip(policy["go-skill-top4"])
    i = top4.index("--prompt-top-episodes")
    assert top4[i + 1] == "4" and top4[:i] + top4[i + 2 :] == strip(policy["go-skill"])
    evals = [c for c in by_script(calls, "evaluate.py") if "go-skill-top4" in flag(c, "--output-dir")]
    assert [flag(c, "--eval-prompt") for c in evals] == ["per-episode", "per-task"]
    assert flag(evals[0], "--output-dir").endswith("go-skill-top4/s1/per-episode")
    assert flag(evals[1], "--output-dir").endswith("go-skill-top4/s1")
    assert {flag(c, "--seed") for c in evals} == {"1"}
    assert "--eval-prompt" not in next(
        c for c in by_script(calls, "evaluate.py") if "/go-skill/" in flag(c, "--output-dir")
    )
    (parity,) = by_script(calls, "scripts/official_parity.py")
    assert flag(parity, "--eval-prompt") == "both" and flag(parity, "--official-dir") == str(official)


def test_finished_runs_are_skipped_and_seeds_are_passed(tmp_path):
    first = run_compare(tmp_path, "bc", seeds=("1", "2"))
    assert sorted(flag(c, "--seed") for c in by_script(first, "train_policy.py")) == ["1", "2"]
    (tmp_path / "calls.txt").unlink()
    again = run_compare(tmp_path, "bc", seeds=("1", "2", "3"))  # seeds 1-2 have results.json: only 3 runs
    assert [flag(c, "--seed") for c in by_script(again, "train_policy.py")] == ["3"]
    assert [flag(c, "--seed") for c in by_script(again, "evaluate.py")] == ["3"]


def test_bf16_off_and_floor_steps_reach_every_training(tmp_path):
    calls = run_compare(tmp_path, "go-skill bc-floor prompt-dt", BF16="0", FLOOR_ITERS="20000")
    trainings = by_script(calls, "extract_skills.py") + by_script(calls, "train_policy.py")
    assert len(trainings) == 4 and all("--no-bf16" in c for c in trainings)
    assert not any("--no-bf16" in c for c in by_script(calls, "evaluate.py"))  # evaluation runs in fp32 anyway
    assert flag(by_method(calls, "train_policy.py")["bc-floor"], "--iters") == "20000"
    (tmp_path / "default").mkdir()
    default = run_compare(tmp_path / "default", "bc-floor")
    assert "--no-bf16" not in default[0] and flag(default[0], "--iters") == "10000"
