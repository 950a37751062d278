"""Stage 5 (finetune_ml45.py): transfer of the pre-trained skills and policy to held-out tasks (Sec. 3.4).

Pre-training is that of the session fixtures (tests/conftest.py): scripted reach + push, the tiny
skill model `skills_a` and the GO-Skill policy trained on its skills. The held-out task is a third
one, drawer-close, with a tiny scripted dataset of 5 episodes (noise std 1 -> 0). The fine-tuning
runs are made as a user makes them, `python finetune_ml45.py ...` in a subprocess with tiny
settings, the working directory a temporary folder (TensorBoard writes `runs/` there); the tests
assert on what the runs wrote: with the goal encoder and codebook frozen, the skill decoder and the
policy are fine-tuned side by side on the expert end of the held-out data.
"""

from __future__ import annotations

import ast
import json
import math
import os
from pathlib import Path
from types import SimpleNamespace

# The stage scripts set torch's thread count to the number of cores; on a machine that is busy with
# another job, spinning OpenMP workers make tiny runs ~50x slower. Passive waiting changes no result.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch
from helpers import (
    H_DEFAULT,
    OBS_DIM,
    assert_one_error_line,
    describe,
    no_tmp_files,
    run_cli,
    run_stage,
    save_proc,
    saved_proc,
    shared,
    with_flag,
)

import evaluate as ev
import extract_skills as es
import finetune_ml45 as fm
import goskill_utils as gu

HELDOUT = "drawer-close-v3"
HELDOUT_EPISODES = 5
HELDOUT_ARGS = ["--behavior", "scripted", "--tasks", "drawer-close", "--episodes-per-task", str(HELDOUT_EPISODES)]
FT_ITERS = 20
FT_TINY = [
    "--tasks",
    "drawer-close",
    "--iters",
    str(FT_ITERS),
    "--eval-every",
    "10",
    "--episodes-per-task",
    "1",
    "--envs-per-task",
    "1",
    "--expert-fraction",
    "0.4",
    "--no-cuda",
]
EXPERT_EPISODES = 2  # round(0.4 * 5): the last two episodes in collection order (noise std 0.25 and 0)
SCRATCH_EXTRACT = 12
FROZEN = ("goal_encoder.", "vq.")  # the skill set: goal encoder and codebook
BUFFERS = ("obs_mean", "obs_std", "act_std")  # normalisation, not trained


# ----------------------------------------------------------------------------------------------
# fixtures: the held-out data, the pre-trained pair and the fine-tuning runs
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def heldout(tmp_path_factory) -> Path:
    """Scripted drawer-close, 5 episodes (noise std 1, 0.75, 0.5, 0.25, 0): `<folder>/data/<task>.npz`."""
    build = lambda folder: run_stage("collect_sac", [*HELDOUT_ARGS, "--data-dir", folder / "data"], folder)
    return shared(tmp_path_factory, "heldout", HELDOUT_ARGS, build) / "data"


@pytest.fixture(scope="session")
def pretrained(skills_a, policies) -> SimpleNamespace:
    """The pre-trained pair: skills_a's final `skills.pt` and the GO-Skill policy trained on its skills."""
    return SimpleNamespace(skill=skills_a.out / "skills.pt", policy=policies("go-skill").path)


def finetune_args(cwd: Path, skill, policy, data, args, *extra) -> list:
    return [
        "--skill-checkpoint", skill, "--policy-checkpoint", policy, "--data-dir", data, "--output-dir", cwd / "out",
        *args, *extra,
    ]  # fmt: skip


def finetune(cwd: Path, skill, policy, data, args=FT_TINY, *extra) -> SimpleNamespace:
    """A fine-tuning run as a user starts it (a subprocess); it must succeed."""
    proc = run_stage("finetune_ml45", finetune_args(cwd, skill, policy, data, args, *extra), cwd)
    return SimpleNamespace(cwd=cwd, out=cwd / "out", proc=proc)


def shared_finetune(tmp_path_factory, name: str, pretrained, heldout, *extra) -> SimpleNamespace:
    """`finetune` once per session (helpers.shared: one build for all xdist workers)."""
    build = lambda folder: save_proc(
        folder, finetune(folder, pretrained.skill, pretrained.policy, heldout, FT_TINY, *extra).proc
    )
    folder = shared(tmp_path_factory, name, [pretrained.skill, pretrained.policy, heldout, *FT_TINY, *extra], build)
    return SimpleNamespace(cwd=folder, out=folder / "out", proc=saved_proc(folder))


def finetune_fails(cwd: Path, skill, policy, data, *words, args=FT_TINY) -> str:
    """The run stops with one `error:` line naming `words`, and writes nothing (run in this process:
    `helpers.run_cli`)."""
    out = cwd / "out"
    proc = run_cli("finetune_ml45", finetune_args(cwd, skill, policy, data, args), cwd)
    line = assert_one_error_line(proc, *words)
    assert not out.exists() or not any(out.iterdir()), sorted(p.name for p in out.iterdir())
    no_tmp_files(out)
    return line


@pytest.fixture(scope="session")
def finetuned(tmp_path_factory, pretrained, heldout) -> SimpleNamespace:
    """The pre-trained pair fine-tuned on drawer-close for 20 iterations, evaluated at 0, 10 and 20."""
    return shared_finetune(tmp_path_factory, "finetuned", pretrained, heldout)


@pytest.fixture(scope="session")
def scratch(tmp_path_factory, pretrained, heldout) -> SimpleNamespace:
    """--from-scratch: 12 extraction iterations on drawer-close, then the same 20 side by side."""
    return shared_finetune(
        tmp_path_factory,
        "scratch",
        pretrained,
        heldout,
        "--from-scratch",
        "--scratch-extract-iters",
        str(SCRATCH_EXTRACT),
    )


def load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def expert_end(heldout: Path) -> dict:
    """The fine-tuning data by hand: the last 2 of drawer-close's 5 episodes in collection order."""
    d = gu.load_datasets(str(heldout), [HELDOUT])[HELDOUT]
    order = np.argsort(d["collection_order"])
    return {k: v[order[-EXPERT_EPISODES:]] for k, v in d.items() if isinstance(v, np.ndarray)}


# ----------------------------------------------------------------------------------------------
# 1. the fine-tuning data: the expert end of each task's collection order
# ----------------------------------------------------------------------------------------------
def test_expert_slice_is_the_end_of_the_collection_order(heldout):
    d = gu.load_datasets(str(heldout), [HELDOUT])[HELDOUT]
    assert d["collection_order"].tolist() == list(range(HELDOUT_EPISODES))
    s = fm.expert_slice(d, 0.4)
    assert s["rewards"].shape[0] == EXPERT_EPISODES
    assert s["collection_order"].tolist() == [3, 4]
    assert s["noise_std"].tolist() == pytest.approx([0.25, 0.0])  # the least noisy episodes
    for k, v in d.items():
        if isinstance(v, np.ndarray):
            assert np.array_equal(s[k], v[-EXPERT_EPISODES:]), k
    assert s["metadata"] == d["metadata"]
    # round(fraction * N) episodes, at least one
    assert [fm.expert_slice(d, f)["rewards"].shape[0] for f in (0.01, 0.2, 0.5, 1.0)] == [1, 1, 2, 5]


# ----------------------------------------------------------------------------------------------
# 2. the fine-tuning run: frozen skills, decoder and policy fine-tuned side by side
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_finetune_freezes_encoder_and_codebook_and_trains_decoder_and_policy(finetuned, pretrained):
    pre, ft = load(pretrained.skill), load(finetuned.out / "skills.pt")
    assert ft["model_args"] == pre["model_args"] and ft["model"].keys() == pre["model"].keys()
    changed = {k for k, v in pre["model"].items() if not torch.equal(v, ft["model"][k])}
    frozen = {k for k in pre["model"] if k.startswith(FROZEN)}
    assert frozen and not frozen & changed, f"fine-tuning moved the frozen skills: {sorted(frozen & changed)}"
    assert not changed & set(BUFFERS), "fine-tuning changed the pre-trained normalisation"
    decoder = set(pre["model"]) - frozen - set(BUFFERS)  # decoder., embed_*, action_head.
    assert any(k.startswith("decoder.") for k in decoder) and any(k.startswith("action_head.") for k in decoder)
    assert decoder == changed, f"decoder weights not fine-tuned: {sorted(decoder - changed)}"
    assert ft["stage"] == "enhance" and ft["step"] == FT_ITERS and ft["tasks"] == [HELDOUT]

    ppre, pft = load(pretrained.policy), load(finetuned.out / "policy.pt")
    assert pft["model_args"] == ppre["model_args"] and pft["policy"] == "go-skill" and pft["step"] == FT_ITERS
    unchanged = [k for k, v in ppre["model"].items() if torch.equal(v, pft["model"][k])]
    assert not unchanged, f"policy weights not fine-tuned: {unchanged}"
    no_tmp_files(finetuned.out)


def test_finetune_keeps_the_skill_set_and_trains_on_the_expert_end(finetuned, pretrained, heldout):
    stdout = finetuned.proc.stdout
    pre, ft, pft = load(pretrained.skill), load(finetuned.out / "skills.pt"), load(finetuned.out / "policy.pt")
    assert isinstance(pre["skill_set_id"], str)
    assert ft["skill_set_id"] == pre["skill_set_id"] == pft["skill_set_id"] == load(pretrained.policy)["skill_set_id"]
    # the script says how many episodes per task it fine-tunes on: 2 of 5 at --expert-fraction 0.4
    assert f"fine-tuning data: {HELDOUT} {EXPERT_EPISODES} ep" in stdout, describe(finetuned.proc)
    # ... and labels every window of those 2 episodes with the frozen skills
    line = next(ln for ln in stdout.splitlines() if ln.startswith("skills in the held-out data: "))
    counts = ast.literal_eval(line.split(": ", 1)[1])
    assert sum(counts.values()) == EXPERT_EPISODES * (gu.EPISODE_LEN - H_DEFAULT + 1), line
    # the policy's prompt and target return are those of the best expert-end episode
    d = expert_end(heldout)
    best = int(np.argmax(d["rewards"].sum(1)))
    assert pft["tasks"] == [HELDOUT] and pft["horizon"] == H_DEFAULT
    assert pft["target_returns"][HELDOUT] == pytest.approx(float(d["rewards"][best].sum()), rel=1e-5)
    K_star = pft["prompts"]["states"].shape[2]  # [tasks, top episodes, K*, S]: the tails of the best episodes
    n_dec = (gu.EPISODE_LEN - H_DEFAULT) // H_DEFAULT + 1
    obs = torch.as_tensor(d["observations"][best, [H_DEFAULT * k for k in range(n_dec - K_star, n_dec)]])
    assert torch.allclose(pft["prompts"]["states"][0, 0], (obs - pre["obs_mean"]) / pre["obs_std"], atol=1e-5)
    # the pre-trained normalisation is kept: the frozen encoder sees states as in pre-training
    assert torch.equal(pft["obs_mean"], pre["obs_mean"]) and torch.equal(ft["obs_mean"], pre["obs_mean"])


def test_finetune_writes_results_and_curve(finetuned, pretrained, heldout, tmp_path):
    res = json.loads((finetuned.out / "results.json").read_text())
    assert set(res["tasks"]) == {HELDOUT}
    v = res["tasks"][HELDOUT]
    assert {"success_rate", "mean_return", "episodes"} <= set(v)
    assert v["episodes"] == 1 and 0 <= v["success_rate"] <= 1 and math.isfinite(v["mean_return"])
    assert res["mean_success_rate"] == pytest.approx(v["success_rate"])
    assert res["mean_return"] == pytest.approx(v["mean_return"])
    assert res["from_scratch"] is False and res["iters"] == FT_ITERS
    assert res["skill_checkpoint"] == str(finetuned.out / "skills.pt")
    assert res["policy_checkpoint"] == str(finetuned.out / "policy.pt")
    assert HELDOUT in (finetuned.out / "results.md").read_text()

    curve = json.loads((finetuned.out / "curve.json").read_text())
    assert curve["from_scratch"] is False
    assert [c["iteration"] for c in curve["curve"]] == [0, 10, 20]
    for c in curve["curve"]:
        assert 0 <= c["mean_success_rate"] <= 1 and math.isfinite(c["mean_return"]) and set(c["tasks"]) == {HELDOUT}
    for it in (0, 10):
        assert f"iteration {it}: success" in finetuned.proc.stdout
    no_tmp_files(finetuned.out)


@pytest.mark.slow
def test_curve_point_is_the_model_of_that_iteration(finetuned, pretrained, heldout, tmp_path):
    res = json.loads((finetuned.out / "results.json").read_text())
    v = res["tasks"][HELDOUT]
    curve = json.loads((finetuned.out / "curve.json").read_text())
    # a curve point is the evaluation of the model of that iteration: a longer run (30 iterations, the same seed,
    # so the same first 20 steps) has at iteration 20 exactly the result with which this 20-iteration run ended
    longer = finetune(tmp_path, pretrained.skill, pretrained.policy, heldout, with_flag(FT_TINY, "--iters", "30"))
    long_curve = json.loads((longer.out / "curve.json").read_text())["curve"]
    assert [c["iteration"] for c in long_curve] == [0, 10, 20, 30]
    assert res["mean_return"] != curve["curve"][0]["mean_return"]  # the comparison below can tell models apart
    assert long_curve[2]["tasks"][HELDOUT]["returns"] == pytest.approx(v["returns"], rel=1e-4)
    assert long_curve[2]["tasks"][HELDOUT]["success"] == v["success"]
    assert long_curve[1]["mean_return"] == pytest.approx(curve["curve"][1]["mean_return"], rel=1e-4)


@pytest.mark.slow
def test_evaluate_loads_the_finetuned_checkpoints(finetuned, tmp_path):
    out = tmp_path / "results"
    proc = run_stage(
        "evaluate",
        [
            "--skill-checkpoint",
            finetuned.out / "skills.pt",
            "--policy-checkpoint",
            finetuned.out / "policy.pt",
            "--episodes-per-task",
            "1",
            "--envs-per-task",
            "1",
            "--output-dir",
            out,
            "--no-cuda",
        ],
        tmp_path,
    )
    assert "warning" not in proc.stdout + proc.stderr, describe(proc)
    res = json.loads((out / "results.json").read_text())
    assert set(res["tasks"]) == {HELDOUT} and res["tasks"][HELDOUT]["episodes"] == 1  # the policy's tasks
    # the same episode (seed 1, goal 0) with the saved checkpoints: the fine-tuned run's final result
    ft = json.loads((finetuned.out / "results.json").read_text())
    assert res["mean_return"] == pytest.approx(ft["mean_return"], rel=1e-4), (res["tasks"], ft["tasks"])


# ----------------------------------------------------------------------------------------------
# 3. --from-scratch: same sizes, no pre-training
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_from_scratch_trains_a_new_skill_set(scratch, pretrained, heldout):
    assert f"extracted skills on the held-out tasks for {SCRATCH_EXTRACT} iterations" in scratch.proc.stdout
    assert f"fine-tuning data: {HELDOUT} {EXPERT_EPISODES} ep" in scratch.proc.stdout
    pre, sc, psc = load(pretrained.skill), load(scratch.out / "skills.pt"), load(scratch.out / "policy.pt")
    assert sc["model_args"] == pre["model_args"] and psc["model_args"] == load(pretrained.policy)["model_args"]
    assert isinstance(sc["skill_set_id"], str) and sc["skill_set_id"] != pre["skill_set_id"]
    assert psc["skill_set_id"] == sc["skill_set_id"]
    assert any(not torch.equal(v, sc["model"][k]) for k, v in pre["model"].items() if k.startswith("goal_encoder."))
    assert not torch.equal(pre["model"]["vq.codebook"], sc["model"]["vq.codebook"])
    # the skills were extracted, not left at their initialisation: the goal encoder and the codebook (frozen in
    # the side-by-side phase) moved away from the fresh init of the same seed, and the codebook was fitted to
    # the held-out data (k-means): its codes lie among the held-out goal embeddings
    torch.manual_seed(1)  # --seed 1: the init of --from-scratch
    fresh = es.SkillModel(es.SkillModelConfig(**sc["model_args"])).state_dict()
    for k in fresh:
        if k.startswith(("goal_encoder.", "vq.")):
            assert not torch.allclose(fresh[k], sc["model"][k]), f"{k} is still at its fresh initialisation"
    model, _ = es.load_skill_model(str(scratch.out / "skills.pt"))
    d = expert_end(heldout)
    obs_n = model.normalize(torch.as_tensor(d["observations"]))
    with torch.no_grad():
        z = model.goal_encoder(obs_n[:, H_DEFAULT:] - obs_n[:, :-H_DEFAULT]).flatten(0, 1)
        near = torch.cdist(model.vq.codebook, z).min(1).values.median()
        fresh_near = torch.cdist(fresh["vq.codebook"], z).min(1).values.median()
    assert near < 0.5 * fresh_near, (near, fresh_near)
    # normalisation from the held-out (expert-end) data, not the pre-training data
    mean, std, _ = gu.pooled_stats({HELDOUT: expert_end(heldout)})
    assert torch.allclose(sc["obs_mean"], mean, atol=1e-4) and torch.allclose(sc["obs_std"], std, rtol=1e-4)
    assert torch.equal(psc["obs_mean"], sc["obs_mean"])
    ev.load_agent(str(scratch.out / "skills.pt"), str(scratch.out / "policy.pt"), "cpu")  # a matching pair

    res = json.loads((scratch.out / "results.json").read_text())
    assert res["from_scratch"] is True and res["iters"] == FT_ITERS and set(res["tasks"]) == {HELDOUT}
    curve = json.loads((scratch.out / "curve.json").read_text())
    assert curve["from_scratch"] is True and [c["iteration"] for c in curve["curve"]] == [0, 10, 20]
    no_tmp_files(scratch.out)


# ----------------------------------------------------------------------------------------------
# 4. held-out tasks that were in pre-training
# ----------------------------------------------------------------------------------------------
def test_heldout_task_in_pretraining_is_one_error_line(pretrained, dataset, tmp_path):
    finetune_fails(
        tmp_path,
        pretrained.skill,
        pretrained.policy,
        dataset,
        "--allow-pretrain-overlap",
        "reach-v3",
        args=with_flag(FT_TINY, "--tasks", "reach"),
    )


@pytest.mark.slow
def test_allow_pretrain_overlap_warns_and_runs(pretrained, dataset, tmp_path):
    args = with_flag(with_flag(FT_TINY, "--tasks", "reach"), "--iters", "2")
    run = finetune(tmp_path, pretrained.skill, pretrained.policy, dataset, args, "--allow-pretrain-overlap")
    warnings = [ln for ln in (run.proc.stdout + run.proc.stderr).splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "reach-v3" in warnings[0] and "pre-training" in warnings[0], describe(run.proc)
    assert not [ln for ln in run.proc.stderr.splitlines() if ln.startswith("error:")], describe(run.proc)
    assert "fine-tuning data: reach-v3 2 ep" in run.proc.stdout  # round(0.4 * 4) of the pre-training episodes
    res = json.loads((run.out / "results.json").read_text())
    assert set(res["tasks"]) == {"reach-v3"} and res["iters"] == 2
    assert load(run.out / "policy.pt")["tasks"] == ["reach-v3"]


# ----------------------------------------------------------------------------------------------
# 5. bad input: one clear line, nothing written
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("side", ["data", "checkpoint"])
def test_observation_size_mismatch_is_one_error_line(side, pretrained, heldout, tmp_path):
    skill, data = pretrained.skill, heldout
    if side == "data":  # held-out observations with 38 features: the loader rejects the file
        data = tmp_path / "data"
        src = heldout / f"{HELDOUT}.npz"
        with np.load(src, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "metadata"}
        arrays["observations"] = np.ascontiguousarray(arrays["observations"][:, :, : OBS_DIM - 1])
        gu.save_npz_atomic(str(data / f"{HELDOUT}.npz"), arrays, gu.read_metadata(str(src)))
        words = [f"{HELDOUT}.npz", "observations", str(OBS_DIM - 1)]
    else:  # a consistent skill checkpoint (same skill set id) for 38-feature states
        ck = load(pretrained.skill)
        model_args = {**ck["model_args"], "obs_dim": OBS_DIM - 1}
        ck.update(
            model_args=model_args,
            model=es.SkillModel(es.SkillModelConfig(**model_args)).state_dict(),
            obs_mean=torch.zeros(OBS_DIM - 1),
            obs_std=torch.ones(OBS_DIM - 1),
        )
        skill = tmp_path / "skills38.pt"
        torch.save(ck, skill)
        words = [str(skill), "obs_dim", str(OBS_DIM), str(OBS_DIM - 1)]
    finetune_fails(tmp_path / "cwd", skill, pretrained.policy, data, *words)


def test_policy_of_another_skill_set_is_one_error_line(pretrained, skills_short, heldout, tmp_path):
    other = skills_short.out / "skills.pt"
    assert load(other)["skill_set_id"] != load(pretrained.policy)["skill_set_id"]
    finetune_fails(tmp_path, other, pretrained.policy, heldout, "skill_set_id", str(pretrained.policy))


@pytest.mark.slow
def test_dt_baseline_policy_is_one_error_line(pretrained, policies, heldout, tmp_path):
    finetune_fails(tmp_path, pretrained.skill, policies("prompt-dt").path, heldout, "'policy'", "prompt-dt", "go-skill")


@pytest.mark.parametrize("flag", ["--eval-every", "--episodes-per-task", "--envs-per-task"])
def test_zero_counts_are_one_error_line(flag, pretrained, heldout, tmp_path):
    """A zero count once gave a traceback (`--eval-every 0` a ZeroDivisionError in the training loop,
    `--episodes-per-task 0` / `--envs-per-task 0` one in evaluate.run_episodes). Expected: one `error:`
    line naming the flag before any work, nothing written."""
    finetune_fails(tmp_path, pretrained.skill, pretrained.policy, heldout, flag, args=with_flag(FT_TINY, flag, "0"))
