"""Stages 3 and 4 (train_policy.py, evaluate.py): the skill-based policy, its baselines and deployment.

Unit tests check the focal loss (Eq. 9), the decision-point sequences (Sec. 3.2) and the deployment
loop (Sec. 3.3, Figure 4) on hand-made numbers and tiny in-process models. The end-to-end tests run
the four stages as a user runs them, `python <stage>.py ...` in subprocesses with tiny settings, the
working directory a temporary folder (TensorBoard writes `runs/` there), and assert on what they wrote.

The tiny scripted dataset, skill-model runs and policies are session fixtures (tests/conftest.py),
built once per pytest session and shared with the other test files.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

# The stage scripts set torch's thread count to the number of cores; on a machine that is busy with
# another job, spinning OpenMP workers make tiny runs ~50x slower. Passive waiting changes no result.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import (
    ACT_DIM,
    EPISODES,
    OBS_DIM,
    POLICY_ARGS,
    POLICY_TINY,
    SKILLS_A_ARGS,
    TASKS,
    TINY,
    assert_one_error_line,
    load_script,
    no_tmp_files,
    random_episodes,
    run_cli,
    run_stage,
    stage_cmd,
    tiny_policy,
    tiny_skill_config,
    with_flag,
)
from helpers import H_DEFAULT as H  # the skill horizon of the shared skill runs
from helpers import M_DEFAULT as M  # their number of skills

import evaluate as ev
import extract_skills as es
import goskill_env as genv
import goskill_utils as gu
import train_policy as tp
from scripts import report

pytestmark = pytest.mark.filterwarnings("ignore:Constant.s. may be too high")  # MetaWorld's scripted experts

POLICY_KEYS = {
    "format_version",
    "kind",
    "policy",
    "model_args",
    "model",
    "tasks",
    "prompts",
    "target_returns",
    "return_scale",
    "obs_mean",
    "obs_std",
    "horizon",
    "benchmark_seed",
    "skill_set_id",
    "step",
}


# ----------------------------------------------------------------------------------------------
# module fixture: evaluate.py on the GO-Skill pair (the session fixtures are in tests/conftest.py)
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def evaluation(tmp_path_factory, skills_a, policies) -> SimpleNamespace:
    """evaluate.py on the GO-Skill pair: 2 episodes per task, 2 envs per task."""
    cwd = tmp_path_factory.mktemp("evaluate")
    pol = policies("go-skill")
    args = [
        "--skill-checkpoint",
        skills_a.out / "skills.pt",
        "--policy-checkpoint",
        pol.path,
        "--episodes-per-task",
        "2",
        "--envs-per-task",
        "2",
        "--output-dir",
        cwd / "results",
        "--no-cuda",
    ]
    proc = run_stage("evaluate", args, cwd)
    return SimpleNamespace(cwd=cwd, out=cwd / "results", proc=proc, skill=skills_a.out / "skills.pt", policy=pol.path)


# ----------------------------------------------------------------------------------------------
# tiny in-process models for the deployment tests
# ----------------------------------------------------------------------------------------------
class CountingPolicy:
    """Wraps a SeqPolicy: records every call's inputs (what SeqAgent uses of a policy, nothing more)."""

    def __init__(self, inner):
        self.inner, self.calls, self.outputs = inner, [], []
        self.cfg, self.K, self.output = inner.cfg, inner.K, inner.output
        self.token_dim, self.max_timestep = inner.token_dim, inner.max_timestep

    def __call__(self, hist, prompt, task=None):
        self.calls.append((tuple(x.clone() for x in hist), tuple(x.clone() for x in prompt)))
        out = self.inner(hist, prompt, task)
        self.outputs.append(out.detach().clone())
        return out


def tiny_agent_parts(kind: str = "go-skill", horizon: int = 4, seed: int = 0, multi_head: bool = False):
    """(policy, policy-checkpoint dict, skill model or None) with random weights, eval mode."""
    torch.manual_seed(seed)
    n_tasks, K, K_star, D, top = len(TASKS), 3, 2, 8, 3
    mean, std = torch.randn(OBS_DIM), torch.rand(OBS_DIM) + 0.5
    skill = None
    if kind == "go-skill":
        skill = es.SkillModel(
            tiny_skill_config(horizon=horizon, n_skills=6, skill_dim=D, dropout=0.1, multi_head=multi_head)
        )
        with torch.no_grad():
            skill.vq.codebook.normal_()
        with torch.no_grad():
            skill.obs_mean.copy_(mean), skill.obs_std.copy_(std)
        skill.eval()
        token_dim, out_dim, output, max_t = D, 6, "skill_index", (gu.EPISODE_LEN - horizon) // horizon + 1
    else:
        token_dim, out_dim, output, max_t = ACT_DIM, ACT_DIM, "action", gu.EPISODE_LEN
    policy = tiny_policy(token_dim=token_dim, out_dim=out_dim, max_timestep=max_t, context_len=K, prompt_len=K_star,
                         use_prompt=kind != "mtdt", output=output).eval()  # fmt: skip
    prompts = {
        "rtg": torch.rand(n_tasks, top, K_star) * 3,
        "states": torch.randn(n_tasks, top, K_star, OBS_DIM),
        "tokens": torch.randn(n_tasks, top, K_star, token_dim),
        "timesteps": torch.arange(K_star).repeat(n_tasks, top, 1),
    }
    pck = {
        "policy": kind,
        "horizon": horizon if kind == "go-skill" else 1,
        "return_scale": 100.0,
        "obs_mean": mean,
        "obs_std": std,
        "tasks": list(TASKS),
        "prompts": prompts,
        "target_returns": {t: 300.0 + 50 * i for i, t in enumerate(TASKS)},
    }
    return policy, pck, skill


def random_rollout(steps: int, n_env: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(steps, n_env, OBS_DIM)), rng.uniform(0, 10, (steps, n_env))


def fake_task_data(n_ep: int = 3, seed: int = 0) -> dict:
    return random_episodes(np.random.default_rng(seed), n_ep, reward_high=10.0)


# ----------------------------------------------------------------------------------------------
# 1. focal loss (Eq. 9), returns-to-go and decision-point sequences (Sec. 3.2)
# ----------------------------------------------------------------------------------------------
LOGITS = torch.tensor([[2.0, 0.5, -1.0], [0.1, 0.2, 0.3], [-0.5, 3.0, 0.0]])
TARGET = torch.tensor([0, 2, 0])


def test_focal_loss_gamma0_is_cross_entropy():
    fl = tp.focal_loss(LOGITS, TARGET, 0.0)
    assert torch.allclose(fl, F.cross_entropy(LOGITS, TARGET, reduction="none"), atol=1e-6)
    # per element over any leading shape [B, L, M]
    logits = torch.randn(2, 5, 7)
    target = torch.randint(0, 7, (2, 5))
    fl = tp.focal_loss(logits, target, 0.0)
    assert fl.shape == (2, 5)
    assert torch.allclose(
        fl, F.cross_entropy(logits.view(-1, 7), target.view(-1), reduction="none").view(2, 5), atol=1e-6
    )


def test_focal_loss_gamma2_by_hand():
    expected = []
    for row, t in zip(LOGITS.tolist(), TARGET.tolist()):
        p = math.exp(row[t]) / sum(math.exp(x) for x in row)  # softmax by hand
        expected.append(-((1 - p) ** 2) * math.log(p))
    fl = tp.focal_loss(LOGITS, TARGET, 2.0)
    assert fl.tolist() == pytest.approx(expected, rel=1e-5)
    # row 0: p = e^2 / (e^2 + e^0.5 + e^-1) = 7.389056 / 9.405656 = 0.785597, -log p = 0.241311,
    # FL = (1 - 0.785597)^2 * 0.241311 = 0.045969 * 0.241311 = 0.011093
    assert fl[0].item() == pytest.approx(0.011093, rel=1e-4)
    # well-classified rows are down-weighted more than hard ones
    ce = F.cross_entropy(LOGITS, TARGET, reduction="none")
    assert (fl < ce).all() and (fl / ce)[0] < (fl / ce)[2]


def test_returns_to_go_at_decision_points():
    rewards = np.stack(
        [
            np.arange(500, dtype=np.float32),
            np.ones(500, np.float32),
            np.where(np.arange(500) == 250, 7.0, 0.0).astype(np.float32),
        ]
    )
    starts = np.arange(0, 500 - H + 1, H)  # 0, 10, ..., 490
    rtg = tp.returns_to_go(rewards, starts)
    assert rtg.shape == (3, 50)
    for j, s in enumerate(starts):
        assert rtg[0, j] == pytest.approx(499 * 500 / 2 - s * (s - 1) / 2)  # sum_{t=s}^{499} t
        assert rtg[1, j] == 500 - s
        assert rtg[2, j] == (7.0 if s <= 250 else 0.0)


@pytest.mark.parametrize("horizon", [10, 7])
def test_build_sequences_go_skill(horizon):
    torch.manual_seed(0)
    skill = es.SkillModel(tiny_skill_config(horizon=horizon, n_skills=6, skill_dim=8, dropout=0.0))
    with torch.no_grad():
        skill.vq.codebook.normal_()
    mean, std = torch.randn(OBS_DIM), torch.rand(OBS_DIM) + 0.5
    with torch.no_grad():
        skill.obs_mean.copy_(mean), skill.obs_std.copy_(std)
    data = fake_task_data()
    seq = tp.build_sequences("go-skill", data, skill, mean, std, 1000.0, horizon)
    starts = np.arange(0, gu.EPISODE_LEN - horizon + 1)  # every window (stride 1); decisions take every H-th
    assert seq["stride"] == horizon and seq["tokens"] is None  # tokens: the codebook rows, looked up when sampled
    obs = torch.as_tensor(data["observations"])
    assert torch.allclose(seq["states"], (obs[:, starts] - mean) / std, atol=1e-6)
    # labels by hand: the nearest code of G(s_{p+H} - s_p) for every window start p (Eq. 4, 5)
    obs_n = (obs - mean) / std
    with torch.no_grad():
        z = skill.goal_encoder(obs_n[:, starts + horizon] - obs_n[:, starts])  # [3, W, D]
        want = torch.cdist(z, skill.vq.codebook.detach()[None].expand(3, -1, -1)).argmin(-1)
    assert seq["targets"].shape == (3, len(starts)) and torch.equal(seq["targets"], want)
    assert torch.allclose(seq["rtg"], torch.as_tensor(tp.returns_to_go(data["rewards"], starts)) / 1000.0)
    assert torch.allclose(seq["returns"], torch.as_tensor(data["rewards"]).sum(1), rtol=1e-5)


def test_build_sequences_dt_baselines_every_step():
    data = fake_task_data()
    mean, std = torch.zeros(OBS_DIM), torch.ones(OBS_DIM) * 2
    seq = tp.build_sequences("prompt-dt", data, None, mean, std, 100.0, 1)
    assert seq["stride"] == 1 and seq["states"].shape == (3, gu.EPISODE_LEN, OBS_DIM)
    assert torch.equal(seq["tokens"], torch.as_tensor(data["actions"])) and torch.equal(seq["targets"], seq["tokens"])
    assert torch.allclose(seq["states"], torch.as_tensor(data["observations"][:, :500]) / 2)
    assert torch.allclose(seq["rtg"][:, 0] * 100, torch.as_tensor(data["rewards"]).sum(1), rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# 2. deployment (Sec. 3.3): one policy call every H steps, reached goals against s_T
# ----------------------------------------------------------------------------------------------
def test_deployment_decides_every_H_steps_and_resets_the_reference():
    Hd, N = 4, 2
    policy, pck, skill = tiny_agent_parts("go-skill", Hd)
    wrapped = CountingPolicy(policy)
    agent = ev.SeqAgent(wrapped, pck, skill)
    agent.reset(TASKS)
    steps = 3 * Hd + 2
    obs, rew = random_rollout(steps, N)
    norm = lambda o: (torch.as_tensor(o, dtype=torch.float32) - pck["obs_mean"]) / pck["obs_std"]
    actions = []
    for t in range(steps):
        a = agent.act(obs[t])
        assert a.shape == (N, ACT_DIM) and np.abs(a).max() <= 1
        actions.append(torch.as_tensor(a))
        assert len(wrapped.calls) == t // Hd + 1 == agent.policy_calls, f"step {t}"
        T = (t // Hd) * Hd
        assert torch.allclose(agent.ctx_s[:, 0], norm(obs[T]), atol=1e-6), f"step {t}: reference is not s_{T}"
        # the action is the decoder's on the window since T, as in training (Eq. 7): z_{T,h} = G(s_t - s_T)
        h = t - T
        window = torch.stack([norm(obs[T + i]) for i in range(h + 1)], 1)
        acts = torch.stack([*actions[T:t], torch.zeros(N, ACT_DIM)], 1)
        idx = agent.decisions[-1]
        with torch.no_grad():
            ref = skill.decode(skill.vq.codebook[idx], skill.goals(window), window, acts, idx)[:, h]
        assert torch.allclose(torch.as_tensor(a), ref, atol=1e-5), f"step {t}"
        agent.observe(rew[t])
    assert agent.policy_calls == 4 and len(agent.decisions) == 4
    # each decision is the policy's own choice: the argmax of its logits at the newest state token
    chosen = [out[:, -1].argmax(-1) for out in wrapped.outputs]
    assert all(torch.equal(d, c) for d, c in zip(agent.decisions, chosen))
    assert len(set(torch.cat(chosen).tolist())) > 1  # the choices vary, so a fixed skill would be caught
    scale = pck["return_scale"]
    target = torch.tensor([pck["target_returns"][t] for t in TASKS])
    for k, (hist, prompt) in enumerate(wrapped.calls):
        rtg, states, tokens, timesteps = hist
        n = min(k + 1, policy.K)
        assert rtg.shape == (N, n) and states.shape == (N, n, OBS_DIM)
        # the return-to-go drops by the rewards observed before this decision / return_scale
        expected = target / scale - torch.as_tensor(rew[: k * Hd].sum(0), dtype=torch.float32) / scale
        assert torch.allclose(rtg[:, -1], expected, atol=1e-5), f"decision {k}"
        assert torch.allclose(states[:, -1], norm(obs[k * Hd]), atol=1e-6)
        assert timesteps[0].tolist() == list(range(k + 1 - n, k + 1))
        for j in range(n - 1):  # earlier decisions' tokens are the codebook rows of the chosen skills
            d = k + 1 - n + j
            assert torch.allclose(tokens[:, j], skill.vq.codebook[agent.decisions[d]], atol=1e-6)
        for i in range(N):  # each env's prompt is one of its own task's top-episode tails
            assert any(torch.equal(prompt[1][i], p) for p in pck["prompts"]["states"][i]), f"env {i}"


@pytest.mark.parametrize("kind", ["go-skill", "go-skill-multi-head", "prompt-dt", "mtdt"])
def test_batched_agent_equals_one_env_at_a_time(kind):
    policy, pck, skill = tiny_agent_parts(kind.removesuffix("-multi-head"), 4, multi_head=kind.endswith("head"))
    env_tasks = ["reach-v3", "push-v3", "reach-v3"]
    steps = 2 * 4 + 3
    obs, rew = random_rollout(steps, len(env_tasks), seed=5)
    batched = ev.SeqAgent(policy, pck, skill)
    batched.reset(env_tasks)
    singles = [ev.SeqAgent(policy, pck, skill) for _ in env_tasks]
    for i, (agent, t) in enumerate(zip(singles, env_tasks)):
        agent.reset([t])
        agent.prompt = tuple(p[i : i + 1] for p in batched.prompt)  # the same prompt draw as the batched env i
    diff_rows = False
    for t in range(steps):
        a_b = batched.act(obs[t])
        a_s = np.concatenate([agent.act(obs[t][i : i + 1]) for i, agent in enumerate(singles)])
        np.testing.assert_allclose(a_b, a_s, atol=1e-5, err_msg=f"step {t}")
        diff_rows |= not np.allclose(a_b[0], a_b[1], atol=1e-4)
        batched.observe(rew[t])
        for i, agent in enumerate(singles):
            agent.observe(rew[t][i : i + 1])
    assert diff_rows  # the envs really got different actions (the comparison means something)
    if skill is not None:
        assert torch.equal(batched.skill_usage(), torch.cat([a.skill_usage() for a in singles]))


def test_mh_deployment_uses_each_envs_task_head():
    """MH baselines at deployment: env i's action comes from the head of env i's task (the control: the same
    input through the other task's head gives another action)."""
    _, pck, _ = tiny_agent_parts("mtdt")
    torch.manual_seed(1)
    policy = tiny_policy(context_len=3, prompt_len=2, use_prompt=False, n_task_heads=2).eval()
    agent = ev.SeqAgent(policy, {**pck, "policy": "mh-mtdt"})
    env_tasks = ["push-v3", "reach-v3", "push-v3"]  # task indices 1, 0, 1
    agent.reset(env_tasks)
    obs = random_rollout(1, len(env_tasks), seed=2)[0][0]
    a = torch.as_tensor(agent.act(obs))
    s_n = (torch.as_tensor(obs, dtype=torch.float32) - pck["obs_mean"]) / pck["obs_std"]
    hist = (agent.rtg[:, None], s_n[:, None], torch.zeros(3, 1, ACT_DIM), torch.zeros(3, 1, dtype=torch.long))
    with torch.no_grad():
        own = policy(hist, agent.prompt, torch.tensor([1, 0, 1]))[:, -1].clamp(-1, 1)
        other = policy(hist, agent.prompt, torch.tensor([0, 1, 0]))[:, -1].clamp(-1, 1)
    assert torch.allclose(a, own, atol=1e-5)
    assert not torch.allclose(own, other, atol=1e-3)


# ----------------------------------------------------------------------------------------------
# 3. the four stages end to end
# ----------------------------------------------------------------------------------------------
def test_integration_four_stages(dataset, skills_a, policies, evaluation):
    assert sorted(p.name for p in dataset.glob("*.npz")) == ["push-v3.npz", "reach-v3.npz"]
    assert (skills_a.out / "skills_extract.pt").exists() and (skills_a.out / "skills.pt").exists()
    pol = policies("go-skill")
    pck = torch.load(pol.path, weights_only=True)
    assert POLICY_KEYS <= set(pck), POLICY_KEYS - set(pck)
    sck = torch.load(skills_a.out / "skills_extract.pt", weights_only=True)
    assert pck["policy"] == "go-skill" and pck["step"] == 150 and pck["tasks"] == TASKS
    assert pck["skill_set_id"] == sck["skill_set_id"] and pck["horizon"] == H
    assert pck["model_args"]["output"] == "skill_index" and pck["model_args"]["out_dim"] == M
    assert torch.equal(pck["obs_mean"], sck["obs_mean"]) and torch.equal(pck["obs_std"], sck["obs_std"])
    d = gu.load_datasets(str(dataset), TASKS)
    for t in TASKS:  # the evaluation target return: the best episode's return
        assert pck["target_returns"][t] == pytest.approx(float(d[t]["rewards"].sum(1).max()), rel=1e-5)
    # top 5 of 4 episodes per task: all 4, best first, the best repeated to fill the 5th slot
    assert pck["prompts"]["states"].shape == (len(TASKS), 5, 2, OBS_DIM)
    # the prompts are the last K* = 2 decisions (on the 0, H, 2H grid) of the best episodes, best first
    for i, t in enumerate(TASKS):
        order = np.argsort(-d[t]["rewards"].sum(1), kind="stable")
        tail = d[t]["observations"][order[0], [gu.EPISODE_LEN - 2 * H, gu.EPISODE_LEN - H]]
        want = (torch.as_tensor(tail) - pck["obs_mean"]) / pck["obs_std"]
        assert torch.allclose(pck["prompts"]["states"][i, 0], want, atol=1e-5)
        assert torch.equal(pck["prompts"]["states"][i, 4], pck["prompts"]["states"][i, 0])
        assert len({tuple(pck["prompts"]["states"][i, j, 0, :3].tolist()) for j in range(4)}) == 4  # 4 episodes
        assert pck["prompts"]["timesteps"][i, 0].tolist() == [gu.EPISODE_LEN // H - 2, gu.EPISODE_LEN // H - 1]

    res = json.loads((evaluation.out / "results.json").read_text())
    for key in ("tasks", "mean_success_rate", "mean_return", "skill_checkpoint", "policy_checkpoint", "seed"):
        assert key in res, key
    assert sorted(res["tasks"]) == sorted(TASKS) and res["goals"] == "random"
    for t, v in res["tasks"].items():
        assert {"success_rate", "mean_return", "episodes", "rand_vec"} <= set(v)
        assert v["episodes"] == 2 and 0 <= v["success_rate"] <= 1 and math.isfinite(v["mean_return"])
        # fresh positions: distinct, and none of them a position the data holds for this task
        eval_pos = {tuple(r) for r in v["rand_vec"]}
        assert len(eval_pos) == 2 and not eval_pos & {tuple(r) for r in d[t]["rand_vec"]}
    assert res["mean_success_rate"] == pytest.approx(np.mean([v["success_rate"] for v in res["tasks"].values()]))
    assert res["mean_return"] == pytest.approx(np.mean([v["mean_return"] for v in res["tasks"].values()]))
    assert res["skill_checkpoint"] == str(evaluation.skill) and res["policy_checkpoint"] == str(evaluation.policy)
    assert res["seed"] == 1 and res["format_version"] == gu.RESULTS_VERSION
    assert res["args"]["eval_prompt"] == "per-episode" and res["args"]["episodes_per_task"] == 2  # its own args
    # the effective training precision of both checkpoints (bf16 and fp32 CPUs give other digits), in results.json
    sck = torch.load(evaluation.skill, weights_only=False)
    for key, ck in (("policy", pck), ("skill_model", sck)):
        want = "bf16" if ck["args"]["bf16"] and gu.native_bf16(torch.device("cpu")) else "fp32"
        assert ck["compute"]["precision"] == want and ck["compute"]["device"] == "cpu"
        assert ck["compute"]["device_name"] == gu.device_name(torch.device("cpu")) != ""
        assert ck["compute"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability() != ""
        assert res["compute"][key] == ck["compute"] and res["compute"][key]["torch"] == str(torch.__version__)
    md = (evaluation.out / "results.md").read_text()
    assert all(t in md for t in TASKS) and "mean" in md
    png = (evaluation.out / "skill_usage_eval.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    usage = json.loads((evaluation.out / "skill_usage_eval.json").read_text())
    n_dec = -(-gu.EPISODE_LEN // H)  # decisions per episode
    assert np.array(usage["counts"]).shape == (len(TASKS), M)
    assert np.array(usage["counts"]).sum(1).tolist() == [2 * n_dec] * len(TASKS)
    no_tmp_files(evaluation.out)


# (whether the policy learns, against the majority label and a random agent: tests/test_learning.py)
@pytest.mark.slow
def test_scripted_expert_scores_in_the_evaluation_loop():
    tasks = ["reach-v3", "drawer-close-v3", "button-press-topdown-v3"]

    class Recorder(ev.ScriptedAgent):  # remembers the first observation of each wave
        first = None

        def reset(self, env_tasks):
            super().reset(env_tasks)
            self.fresh = True

        def act(self, obs):
            if self.fresh:
                Recorder.first, self.fresh = obs.copy(), False
            return super().act(obs)

    raw = ev.run_episodes(Recorder(), tasks, 3, 0, envs_per_task=3, seed=1, progress=False)
    for t in tasks:
        assert len(raw["tasks"][t]["success"]) == 3 and len(raw["tasks"][t]["returns"]) == 3
        sr = np.mean(raw["tasks"][t]["success"])
        assert sr >= 0.8, f"{t}: scripted expert success {sr}"
        assert min(raw["tasks"][t]["returns"]) > 0
    res = ev.summarize(raw["tasks"])
    assert res["mean_success_rate"] >= 0.8
    # every episode runs on its own fresh position, and the observed goal is that position's goal
    for t in tasks:
        rv = np.array(raw["tasks"][t]["rand_vec"])
        assert rv.shape[0] == 3 and len({tuple(r) for r in rv}) == 3
    # (the Recorder saw the last wave: button-press-topdown's 3 envs come last in the batch)
    assert Recorder.first.shape[0] == 3 * len(tasks)
    np.testing.assert_allclose(
        Recorder.first[:3, -3:], np.array(raw["tasks"]["reach-v3"]["rand_vec"])[:, -3:], atol=1e-6
    )  # reach: the observed goal is the position's goal
    # the same seed gives the same positions; another seed other ones
    again = ev.run_episodes(ev.ScriptedAgent(), tasks[:1], 3, 0, envs_per_task=3, seed=1, progress=False)
    other = ev.run_episodes(ev.ScriptedAgent(), tasks[:1], 3, 0, envs_per_task=3, seed=2, progress=False)
    assert again["tasks"][tasks[0]]["rand_vec"] == raw["tasks"][tasks[0]]["rand_vec"]
    assert not {tuple(r) for r in other["tasks"][tasks[0]]["rand_vec"]} & {
        tuple(r) for r in again["tasks"][tasks[0]]["rand_vec"]
    }
    # --goals fixed: episode e on MetaWorld's pre-sampled goal e
    fixed = ev.run_episodes(ev.ScriptedAgent(), tasks[:1], 2, 0, envs_per_task=2, seed=1, progress=False, goals="fixed")
    _, goals = genv.make_task_env(tasks[0], 0)
    import pickle

    for e in range(2):
        np.testing.assert_array_equal(fixed["tasks"][tasks[0]]["rand_vec"][e], pickle.loads(goals[e].data)["rand_vec"])


def test_success_is_success_at_any_step_not_the_last():
    """An agent that solves reach with the scripted expert in its first 100 steps, then drives the arm away:
    each episode counts as a success (the paper's rule), although replaying its actions shows that the last
    step is no success (the control)."""

    class SolveThenLeave(ev.ScriptedAgent):
        def reset(self, env_tasks):
            super().reset(env_tasks)
            self.t, self.actions = 0, []

        def act(self, obs):
            a = super().act(obs) if self.t < 100 else np.tile(np.array([0.0, 0.0, 1.0, 0.0]), (len(obs), 1))
            self.t += 1
            self.actions.append(a)
            return a

    agent = SolveThenLeave()
    raw = ev.run_episodes(agent, ["reach-v3"], 2, 0, envs_per_task=2, seed=1, progress=False)["tasks"]["reach-v3"]
    assert raw["success"] == [True, True]
    env, goals = genv.make_task_env("reach-v3", 0)
    for i, rv in enumerate(raw["rand_vec"]):
        genv.replay_reset(env, goals, np.array(rv))
        infos = [env.step(a[i].astype(np.float32))[4] for a in agent.actions]
        assert any(x["success"] for x in infos[:100]) and not infos[-1]["success"], f"episode {i}"


@pytest.mark.slow
def test_multi_wave_evaluation_runs_every_episode_on_its_own_stream():
    """5 episodes per task on 2 envs: 3 waves, the last one partial. Env i's episodes are the next draws of its own
    position stream: with 1 env (3 waves of 1) env 0's positions and the scripted expert's returns are the same."""
    tasks = ["reach-v3", "drawer-close-v3"]
    two = ev.run_episodes(ev.ScriptedAgent(), tasks, 5, 0, envs_per_task=2, seed=1, progress=False)
    one = ev.run_episodes(ev.ScriptedAgent(), tasks, 3, 0, envs_per_task=1, seed=1, progress=False)
    for t in tasks:
        r2, r1 = two["tasks"][t], one["tasks"][t]
        assert len(r2["returns"]) == len(r2["success"]) == len(r2["rand_vec"]) == 5
        assert len({tuple(v) for v in r2["rand_vec"]}) == 5  # a fresh position for every episode
        # episode order: wave-major, env i = episode % 2; env 0 ran episodes 0, 2, 4
        assert [r2["rand_vec"][e] for e in (0, 2, 4)] == r1["rand_vec"]
        np.testing.assert_allclose([r2["returns"][e] for e in (0, 2, 4)], r1["returns"], rtol=1e-6)
        assert min(r2["returns"]) > 1000  # every episode ran all its steps with the expert
    res = ev.summarize(two["tasks"])
    assert res["tasks"]["reach-v3"]["episodes"] == 5


def test_target_return_overrides_the_prompt_target():
    """--target-return replaces each task's best-episode return as the first return-to-go token (Prompt-DT)."""
    policy, pck, skill = tiny_agent_parts("go-skill", 4)
    scale = pck["return_scale"]
    default, fixed = ev.SeqAgent(policy, pck, skill), ev.SeqAgent(policy, pck, skill, target_return=1234.0)
    for agent in (default, fixed):
        agent.reset(TASKS)
    want = torch.tensor([pck["target_returns"][t] for t in TASKS]) / scale
    assert torch.allclose(default.rtg, want) and not torch.allclose(want, torch.full_like(want, 1234.0 / scale))
    assert torch.allclose(fixed.rtg, torch.full((len(TASKS),), 1234.0 / scale))
    obs, _ = random_rollout(1, len(TASKS), seed=2)
    fixed.act(obs[0])
    assert torch.allclose(fixed.hist["rtg"][0], torch.full((len(TASKS),), 1234.0 / scale))  # what the policy saw


def test_eval_prompt_rules_per_episode_and_per_task():
    """--eval-prompt per-episode draws a prompt of the task's pool at every reset; per-task draws once per task
    (the authors' rule) and keeps it for all of the task's episodes, whatever the waves."""
    policy, pck, skill = tiny_agent_parts("go-skill", 4)
    pool = pck["prompts"]["rtg"].shape[1]
    assert pool > 1

    def drawn(agent) -> list[int]:  # which pool entry each env got, per reset
        ti = [agent.task_index[t] for t in TASKS]
        rows = []
        for _ in range(12):
            agent.reset(TASKS)
            p = pck["prompts"]["states"][ti]  # [T, pool, K*, S]
            rows.append([int((p[j] == agent.prompt[1][j]).flatten(1).all(1).nonzero()[0]) for j in range(len(ti))])
        return rows

    per_task = drawn(ev.SeqAgent(policy, pck, skill, eval_prompt="per-task"))
    assert all(row == per_task[0] for row in per_task)
    per_episode = drawn(ev.SeqAgent(policy, pck, skill))
    assert len({tuple(row) for row in per_episode}) > 1  # 12 resets of 2 tasks: fresh draws
    assert all(0 <= i < pool for row in per_episode + per_task for i in row)


@pytest.mark.slow
def test_sub_optimal_split_goes_through_the_training_stages(dataset, tmp_path):
    """--data-quality sub-optimal: the skill model and the policy see the first half of every task's episodes in
    collection order; the policy's target return is the best return of that half, not of all the data."""
    skills, pol = tmp_path / "skills", tmp_path / "policy"
    sub = ["--data-quality", "sub-optimal", "--data-dir", dataset]
    proc = run_stage(
        "extract_skills",
        [*TINY, "--extract-iters", "30", "--enhance-iters", "5", *sub, "--output-dir", skills],
        tmp_path,
    )
    assert f"{len(TASKS)} tasks, {len(TASKS) * EPISODES // 2} episodes" in proc.stdout, proc.stdout
    sck = torch.load(skills / "skills.pt", weights_only=True)
    assert sck["data_quality"] == "sub-optimal"
    args = with_flag(POLICY_ARGS["go-skill"], "--iters", "10")
    run_stage(
        "train_policy", [*args, *sub, "--skill-checkpoint", skills / "skills_extract.pt", "--output-dir", pol], tmp_path
    )
    pck = torch.load(pol / "policy.pt", weights_only=True)
    assert pck["data_quality"] == "sub-optimal"
    full = gu.load_datasets(str(dataset), TASKS)
    for i, t in enumerate(TASKS):
        order = np.argsort(full[t]["collection_order"])
        first, second = order[: EPISODES // 2], order[EPISODES // 2 :]
        returns = full[t]["rewards"].sum(1)
        assert pck["target_returns"][t] == pytest.approx(float(returns[first].max()), rel=1e-5)
        # the prompts are tails of first-half episodes only: their last state is s_{L-H} of one of those
        s_end = (torch.as_tensor(full[t]["observations"][:, gu.EPISODE_LEN - H]) - pck["obs_mean"]) / pck["obs_std"]
        from_episode = [int(torch.cdist(p[-1:], s_end).argmin()) for p in pck["prompts"]["states"][i]]
        assert set(from_episode) == set(first.tolist()) and not set(from_episode) & set(second.tolist())


# ----------------------------------------------------------------------------------------------
# 4. the policy variants
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["go-skill", "prompt-dt", "mtdt", "mh-prompt-dt", "mh-mtdt", "bc"])
def test_policy_variant_trains_and_acts(kind, policies, skills_a):
    pol = policies(kind)
    pck = torch.load(pol.path, weights_only=True)
    assert pck["policy"] == kind
    if kind == "bc":  # an MLP state -> action: no prompt, no task id
        assert set(pck["model_args"]) == {"obs_dim", "act_dim", "hidden", "n_layers"}
    else:
        assert pck["model_args"]["use_prompt"] == (kind in ("go-skill", "prompt-dt", "mh-prompt-dt"))
        assert pck["model_args"]["output"] == ("skill_index" if kind == "go-skill" else "action")
        assert pck["model_args"]["n_task_heads"] == (len(TASKS) if kind.startswith("mh-") else 1)
        assert pck["model"]["head.weight"].shape[0] == pck["model_args"]["out_dim"] * pck["model_args"]["n_task_heads"]
    assert (pck["skill_set_id"] is None) == (kind != "go-skill")
    agent, pck2 = ev.load_agent(str(skills_a.out / "skills.pt"), str(pol.path), "cpu")
    assert (agent.skill is None) == (kind != "go-skill") and agent.H == (H if kind == "go-skill" else 1)
    raw = ev.run_episodes(agent, ["reach-v3"], 1, pck2["benchmark_seed"], envs_per_task=1, progress=False)
    r = raw["tasks"]["reach-v3"]
    assert len(r["success"]) == 1 and math.isfinite(r["returns"][0]) and r["returns"][0] > 0
    assert agent.policy_calls == (gu.EPISODE_LEN // H if kind == "go-skill" else gu.EPISODE_LEN)
    if kind == "go-skill":
        usage = r["usage"][0]
        assert usage.shape == (gu.EPISODE_LEN // H,) and usage.min() >= 0 and usage.max() < M


@pytest.mark.slow
def test_mtdt_sees_no_prompt(policies):
    outs = {}
    for kind in ("mtdt", "prompt-dt"):
        policy, pck = tp.load_policy(str(policies(kind).path))
        assert policy.use_prompt == (kind == "prompt-dt")
        g = torch.Generator().manual_seed(0)
        K = policy.K
        hist = (
            torch.rand(2, K, generator=g),
            torch.randn(2, K, OBS_DIM, generator=g),
            torch.rand(2, K, ACT_DIM, generator=g) * 2 - 1,
            torch.arange(K).repeat(2, 1),
        )
        p = {k: v[:, 0] for k, v in pck["prompts"].items()}  # each task's best episode's tail: [2, K*, ...]
        prompt = (p["rtg"], p["states"], p["tokens"], p["timesteps"])
        other = (
            p["rtg"] + 1.0,
            p["states"] + torch.randn(p["states"].shape, generator=g),
            -p["tokens"],
            p["timesteps"] - 3,
        )
        with torch.no_grad():
            outs[kind] = (policy(hist, prompt), policy(hist, other))
    assert torch.equal(*outs["mtdt"]), "MTDT's output depends on the prompt"
    assert not torch.allclose(*outs["prompt-dt"], atol=1e-5)  # Prompt-DT's does (the check can fail)

    # the deployed MTDT agent acts the same with altered prompts
    policy, pck = tp.load_policy(str(policies("mtdt").path))
    pck_other = {**pck, "prompts": {k: v + 1 for k, v in pck["prompts"].items()}}
    env, goals = genv.make_task_env("reach-v3", 0)
    env.set_task(goals[0])
    obs = env.reset()[0][None]
    a, b = ev.SeqAgent(policy, pck), ev.SeqAgent(policy, pck_other)
    a.reset(["reach-v3"]), b.reset(["reach-v3"])
    for _ in range(20):
        act = a.act(obs)
        assert np.array_equal(act, b.act(obs))
        obs, r, *_ = env.step(act[0])
        obs = obs[None]
        a.observe(np.array([r])), b.observe(np.array([r]))


# ----------------------------------------------------------------------------------------------
# 5. bad input to evaluate.py: one line, nothing written
# ----------------------------------------------------------------------------------------------
def _evaluate_fails(cwd: Path, skill, policy, *extra) -> subprocess.CompletedProcess:
    out = cwd / "results"
    proc = run_cli(
        "evaluate",
        [
            "--skill-checkpoint",
            skill,
            "--policy-checkpoint",
            policy,
            "--episodes-per-task",
            "1",
            "--envs-per-task",
            "1",
            "--output-dir",
            out,
            "--no-cuda",
            *extra,
        ],
        cwd,
    )
    assert not (out / "results.json").exists()
    no_tmp_files(out)
    return proc


def test_evaluate_with_another_skill_set_is_one_error_line(tmp_path, skills_short, policies):
    pol = policies("go-skill")
    proc = _evaluate_fails(tmp_path, skills_short.out / "skills.pt", pol.path)
    assert_one_error_line(proc, "skill_set_id", str(pol.path))


def test_evaluate_task_without_prompt_is_one_error_line(tmp_path, skills_a, policies):
    proc = _evaluate_fails(tmp_path, skills_a.out / "skills.pt", policies("go-skill").path, "--tasks", "drawer-close")
    assert_one_error_line(proc, "drawer-close-v3", "prompt")


@pytest.mark.parametrize("missing", ["policy", "skill"])
def test_evaluate_missing_checkpoint_is_one_error_line(tmp_path, skills_a, policies, missing):
    skill, policy = skills_a.out / "skills.pt", policies("go-skill").path
    if missing == "policy":
        policy = tmp_path / "nope" / "policy.pt"
    else:
        skill = tmp_path / "nope" / "skills.pt"
    proc = _evaluate_fails(tmp_path, skill, policy)
    assert_one_error_line(proc, str(tmp_path / "nope"), "not found")


# ----------------------------------------------------------------------------------------------
# 6. scripts/report.py --aggregate: mean and std over seeds
# ----------------------------------------------------------------------------------------------
def test_aggregate_mean_and_std_by_hand(tmp_path):
    import tyro

    a = {
        "tasks": {
            "reach-v3": {"success_rate": 1.0, "mean_return": 4000.0, "episodes": 50},
            "push-v3": {"success_rate": 0.5, "mean_return": 1000.0, "episodes": 50},
        },
        "mean_success_rate": 0.75,
        "mean_return": 2500.0,
    }
    b = {
        "tasks": {
            "reach-v3": {"success_rate": 0.8, "mean_return": 3000.0, "episodes": 50},
            "push-v3": {"success_rate": 0.1, "mean_return": 600.0, "episodes": 50},
        },
        "mean_success_rate": 0.45,
        "mean_return": 1800.0,
    }
    for name, r in (("a.json", a), ("b.json", b)):
        (tmp_path / name).write_text(json.dumps(r))
    out = tmp_path / "agg"
    report.main(
        tyro.cli(
            report.Args,
            args=["--aggregate", str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--output-dir", str(out)],
        )
    )
    res = json.loads((out / "results.json").read_text())
    # two seeds: mean = (x1 + x2) / 2, std = |x1 - x2| / 2 (numpy's population std, as the code documents)
    want = {"reach-v3": (0.9, 0.1, 3500.0, 500.0), "push-v3": (0.3, 0.2, 800.0, 200.0)}
    for t, (sr, sr_std, ret, ret_std) in want.items():
        v = res["tasks"][t]
        assert v["success_rate"] == pytest.approx(sr) and v["success_rate_std"] == pytest.approx(sr_std)
        assert v["mean_return"] == pytest.approx(ret) and v["mean_return_std"] == pytest.approx(ret_std)
        assert v["episodes"] == 100
    assert res["mean_success_rate"] == pytest.approx(0.6) and res["mean_success_rate_std"] == pytest.approx(0.15)
    assert res["mean_return"] == pytest.approx(2150.0) and res["mean_return_std"] == pytest.approx(350.0)
    md = (out / "results.md").read_text()
    assert "0.900 ± 0.100" in md and "0.600 ± 0.150" in md
    no_tmp_files(out)
    # a file that is not a results.json: one GoSkillError line
    (tmp_path / "bad.json").write_text(json.dumps({"tasks": {}}))
    with pytest.raises(gu.GoSkillError, match="mean_success_rate") as e:
        report.aggregate([str(tmp_path / "a.json"), str(tmp_path / "bad.json")])
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------
# 6b. scripts/report.py --transfer: Figure 8's curves, mean and std over seeds per label
# ----------------------------------------------------------------------------------------------
def test_transfer_curves_mean_and_std_by_hand(tmp_path):
    import tyro

    def curve(pts):
        return {"curve": [{"iteration": i, "mean_success_rate": sr, "mean_return": r} for i, sr, r in pts]}

    runs = {
        ("pretrained-near-optimal", 1): [(0, 0.2, 1000.0), (500, 0.6, 3000.0)],
        ("pretrained-near-optimal", 2): [(0, 0.4, 1400.0), (500, 0.8, 3400.0)],
        ("from-scratch", 1): [(0, 0.0, 100.0), (500, 0.1, 700.0)],
    }
    paths = []
    for (label, s), pts in runs.items():
        (tmp_path / label / f"s{s}").mkdir(parents=True)
        (tmp_path / label / f"s{s}" / "curve.json").write_text(json.dumps(curve(pts)))
        paths.append(str(tmp_path / label / f"s{s}" / "curve.json"))
    out = tmp_path / "out"
    report.main(tyro.cli(report.Args, args=["--transfer", *paths, "--output-dir", str(out)]))
    assert (out / "transfer_curves.png").stat().st_size > 1000
    rows = {line.split("|")[1].strip(): line for line in (out / "transfer_curves.md").read_text().splitlines()[2:]}
    # two seeds: mean (x1 + x2) / 2, std |x1 - x2| / 2 at each iteration; one seed: std 0
    want = "| pretrained-near-optimal | 2 | 0.300 ± 0.100 | 0.700 ± 0.100 | 3200 ± 200 |"
    assert rows["pretrained-near-optimal"] == want
    assert rows["from-scratch"] == "| from-scratch | 1 | 0.000 ± 0.000 | 0.100 ± 0.000 | 700 ± 0 |"
    # seeds of one label evaluated at other iterations: one line naming the file
    (tmp_path / "pretrained-near-optimal" / "s3").mkdir()
    bad = tmp_path / "pretrained-near-optimal" / "s3" / "curve.json"
    bad.write_text(json.dumps(curve([(0, 0.1, 1.0), (1000, 0.2, 2.0)])))
    with pytest.raises(gu.GoSkillError, match="iterations") as e:
        report.transfer_curves([*paths, str(bad)], str(out))
    assert "\n" not in str(e.value) and str(bad) in str(e.value)


# ----------------------------------------------------------------------------------------------
# 6c. scripts/report.py --skill-usage: Figure 7 as numbers, the data's skill usage against deployment's
# ----------------------------------------------------------------------------------------------
def test_skill_usage_comparison_by_hand(tmp_path, skills_a, evaluation):
    import tyro

    def table(name, counts):
        (tmp_path / name).write_text(json.dumps({"tasks": ["a", "b"], "n_skills": 3, "counts": counts}))
        return str(tmp_path / name)

    # task a: data half skill 0, half skill 1; deployment all skill 0 -> TV 0.5, 2 skills -> 1;
    # task b: data 99.5 % skill 2, 0.5 % skill 0; deployment half and half -> TV 0.495, half on a skill < 1 %
    pair = [table("d.json", [[50, 50, 0], [1, 0, 199]]), table("e.json", [[10, 0, 0], [5, 0, 5]])]
    out = tmp_path / "out"
    report.main(tyro.cli(report.Args, args=["--skill-usage", *pair, "--output-dir", str(out)]))
    res = json.loads((out / "skill_usage.json").read_text())
    assert res["per_task"]["tv"] == pytest.approx([0.5, 0.495])
    assert res["per_task"]["skills_data"] == pytest.approx(
        [2.0, np.exp(-(0.005 * np.log(0.005) + 0.995 * np.log(0.995)))], abs=1e-4
    )
    assert res["per_task"]["skills_eval"] == pytest.approx([1.0, 2.0])
    assert res["per_task"]["rare_in_data"] == pytest.approx([0.0, 0.5])
    assert res["mean"]["tv"] == pytest.approx(0.4975) and res["std"]["tv"] == 0.0
    assert "| a | 0.50 | 2.00 | 1.00 | 0.00 |" in (out / "skill_usage.md").read_text()
    # the files the stages write pair up: extraction's data table and the evaluation's deployment table
    real = [str(skills_a.out / "skill_distribution.json"), str(evaluation.out / "skill_usage_eval.json")]
    res = report.skill_usage_comparison(real, str(tmp_path / "real"))
    assert res["tasks"] == TASKS and all(0.0 <= v <= 1.0 for v in res["per_task"]["tv"])
    # an odd count, or a file of another kind: one line naming the file and the key
    with pytest.raises(gu.GoSkillError, match="pairs"):
        report.skill_usage_comparison(pair[:1], str(out))
    (tmp_path / "bad.json").write_text(json.dumps({"tasks": ["a", "b"]}))
    with pytest.raises(gu.GoSkillError, match="'counts'") as e:
        report.skill_usage_comparison([pair[0], str(tmp_path / "bad.json")], str(out))
    assert "\n" not in str(e.value) and "bad.json" in str(e.value)


# ----------------------------------------------------------------------------------------------
# 7. scripts/report.py --plot: the bar chart of the comparison and the table behind it
# ----------------------------------------------------------------------------------------------
def test_plot_writes_chart_and_table(tmp_path):
    import tyro

    def res(sr, sr_std, ret, ret_std, runs):
        return {
            "tasks": {"reach-v3": {"success_rate": sr, "mean_return": ret, "episodes": 10}},
            "mean_success_rate": sr,
            "mean_success_rate_std": sr_std,
            "mean_return": ret,
            "mean_return_std": ret_std,
            "runs": [f"s{i}/results.json" for i in range(runs)],
        }

    files = {
        ("near-optimal", "go-skill"): res(0.7, 0.05, 3000.0, 120.0, 3),
        ("near-optimal", "mtdt"): res(0.4, 0.1, 2000.0, 300.0, 3),
        ("sub-optimal", "go-skill"): res(0.6, 0.0, 2500.0, 0.0, 3),
    }
    paths = []
    for (q, m), r in files.items():
        (tmp_path / q / m).mkdir(parents=True)
        (tmp_path / q / m / "results.json").write_text(json.dumps(r))
        paths.append(str(tmp_path / q / m / "results.json"))
    out = tmp_path / "out"
    report.main(tyro.cli(report.Args, args=["--plot", *paths, "--output-dir", str(out)]))
    assert (out / "comparison.png").stat().st_size > 1000
    rows = {line.split("|")[1].strip(): line for line in (out / "comparison.md").read_text().splitlines()[2:]}
    assert set(rows) == {"go-skill", "mtdt"}
    assert "0.700 ± 0.050 | 3000 ± 120 | 0.600 ± 0.000 | 2500 ± 0" in rows["go-skill"]
    assert "0.400 ± 0.100 | 2000 ± 300 |  |  | 3" in rows["mtdt"]  # no sub-optimal run: empty cells
    per_task = (out / "comparison_tasks.md").read_text().splitlines()
    assert per_task[0] == "| task | go-skill near-optimal | mtdt near-optimal | go-skill sub-optimal |"
    assert per_task[2] == "| reach-v3 | 0.70 ± 0.00 | 0.40 ± 0.00 | 0.60 ± 0.00 |"
    # a file that is not a results.json: one GoSkillError line naming it
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(gu.GoSkillError, match="bad.json: key 'tasks'"):
        report.main(tyro.cli(report.Args, args=["--plot", str(tmp_path / "bad.json"), "--output-dir", str(out)]))


@pytest.mark.slow
def test_oracle_skills_drive_the_decoder_with_the_data_labels(skills_a, policies, dataset, tmp_path):
    """scripts/oracle_skills.py: on the data's own positions (the latest successful episodes), the oracle
    agent acts with exactly the data's window labels at T = 0, H, 2H, ..., makes no policy call, and the
    unmodified agent runs beside it on the same positions."""
    proc = subprocess.run(
        stage_cmd("scripts/oracle_skills", ["--skill-checkpoint", skills_a.out / "skills.pt",
                                            "--policy-checkpoint", policies("go-skill").path, "--data-dir", dataset,
                                            "--episodes-per-task", "2", "--output-dir", tmp_path / "out"]),  # fmt: skip
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "out" / "oracle_skills.json").read_text())
    model, _ = es.load_skill_model(str(skills_a.out / "skills.pt"))
    assert res["tasks"], "no task replayed"
    for task, r in res["tasks"].items():
        d = gu.load_task_dataset(str(dataset / f"{task}.npz"))
        succeeded = np.flatnonzero(d["success"].any(1))
        assert r["episode_index"] == sorted(succeeded[::-1][:2].tolist())  # the latest successful episodes
        eps = r["episode_index"]
        np.testing.assert_array_equal(np.array(r["rand_vec"]), d["rand_vec"][eps])
        assert r["data_return"] == pytest.approx(float(d["rewards"][eps].sum(1).mean()), rel=1e-6)
        starts = torch.arange(0, 500, model.H)
        want = es.label_skills(model, torch.as_tensor(d["observations"][eps]), torch.as_tensor(d["actions"][eps]),
                               starts)[0]  # fmt: skip
        assert r["oracle_labels"] == want.tolist()
        assert r["oracle_skills"] == r["oracle_labels"]  # the decoder acted with the data's skills
        assert np.array(r["policy_skills"]).shape == (len(eps), 500 // model.H)  # the policy chose its own
        for k in ("oracle_success", "policy_success"):
            assert 0.0 <= r[k] <= 1.0
    assert (tmp_path / "out" / "oracle_skills.md").read_text().count("\n") == len(res["tasks"]) + 3


@pytest.mark.slow
def test_decoder_error_is_the_training_path_error_on_successful_windows(skills_a, policies, dataset, tmp_path):
    """scripts/decoder_error.py: the teacher-forced decoder error with each window's own code equals the
    training forward pass (SkillModel.forward: skill_input -> quantize -> decode) on the same windows of the
    latest successful episodes, and BC's error is its own forward on the same states."""
    args = ["--skill-checkpoint", skills_a.out / "skills.pt", "--bc-checkpoint", policies("bc").path,
            "--data-dir", dataset, "--episodes-per-task", "2", "--output-dir", tmp_path / "out"]  # fmt: skip
    run_stage("scripts/decoder_error", args, tmp_path)
    res = json.loads((tmp_path / "out" / "decoder_error.json").read_text())
    model, _ = es.load_skill_model(str(skills_a.out / "skills.pt"))
    bc, bc_ck = tp.load_policy(str(policies("bc").path))
    bc.eval()
    assert res["tasks"], "no task measured"
    for task, r in res["tasks"].items():
        d = gu.load_task_dataset(str(dataset / f"{task}.npz"))
        eps = np.sort(np.flatnonzero(d["success"].any(1))[::-1][:2])
        starts = list(range(0, 500 - model.H + 1, model.H))
        assert r["episodes"] == len(eps) and r["windows"] == len(eps) * len(starts)
        obs = torch.as_tensor(d["observations"][eps], dtype=torch.float32)
        act = torch.as_tensor(d["actions"][eps], dtype=torch.float32)
        t = torch.tensor(starts)[:, None] + torch.arange(model.H + 1)
        obs_w, act_w = obs[:, t].flatten(0, 1), act[:, t[:, :-1]].flatten(0, 1)
        with torch.no_grad():
            pred = model(model.normalize(obs_w), act_w, 0.0)[0]
            bc_pred = bc((None, (obs_w[:, :-1] - bc_ck["obs_mean"]) / bc_ck["obs_std"], None, None))
        assert r["decoder"] == pytest.approx(es.action_mse(pred, act_w).mean().item(), rel=1e-4)
        assert r["bc"] == pytest.approx(es.action_mse(bc_pred, act_w).mean().item(), rel=1e-4)
        assert len(r["decoder_by_step"]) == model.H


@pytest.mark.slow
def test_snapshots_leave_training_unchanged_and_the_curve_deploys_them(skills_a, dataset, tmp_path):
    """--snapshot-every: the skill model and the policy come out bit for bit as without snapshots; the curve
    has one point per snapshot at iteration t_e + k (the paper's count), and its last point is what
    evaluate.py prints for the same pair of checkpoints, seed and episodes."""
    run = tmp_path / "run"
    run_stage("extract_skills", [*SKILLS_A_ARGS, "--snapshot-every", "20", "--data-dir", dataset, "--output-dir", run],
              tmp_path)  # fmt: skip
    same = torch.load(run / "skills.pt", weights_only=True)["model"]
    ref = torch.load(skills_a.out / "skills.pt", weights_only=True)["model"]
    assert all(torch.equal(same[k], ref[k]) for k in ref)
    assert sorted(p.name for p in run.glob("skills_enhance_*.pt")) == ["skills_enhance_20.pt", "skills_enhance_40.pt"]
    policy = [*POLICY_TINY, "--iters", "40", "--skill-checkpoint", run / "skills_extract.pt", "--data-dir", dataset]
    run_stage("train_policy", [*policy, "--snapshot-every", "20", "--output-dir", run], tmp_path)
    run_stage("train_policy", [*policy, "--output-dir", tmp_path / "plain"], tmp_path)
    a = torch.load(run / "policy.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "plain" / "policy.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    run_stage("scripts/learning_curve", ["--run-dir", run, "--episodes-per-task", "2", "--envs-per-task", "2",
                                         "--seed", "3"], tmp_path)  # fmt: skip
    curve = json.loads((run / "curve.json").read_text())
    assert [q["iteration"] for q in curve["points"]] == [60 + 20, 60 + 40]  # t_e = 60 extraction iterations
    pair = ["--skill-checkpoint", run / "skills_enhance_40.pt", "--policy-checkpoint", run / "policy_40.pt"]
    run_stage("evaluate", [*pair, "--episodes-per-task", "2", "--envs-per-task", "2", "--seed", "3",
                           "--output-dir", tmp_path / "eval"], tmp_path)  # fmt: skip
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert curve["points"][-1]["success"] == res["mean_success_rate"]
    assert curve["points"][-1]["return"] == pytest.approx(res["mean_return"], rel=1e-9)
    assert curve["compute"] == res["compute"] and curve["compute"]["policy"]["precision"] in ("bf16", "fp32")


def test_top_fraction_keeps_each_tasks_best_episodes_in_collection_order():
    """Filtered BC's data: the best ceil(f * n) episodes by return, in their original order."""
    rewards = np.array([[1.0, 1.0], [5.0, 0.0], [0.0, 0.5], [3.0, 3.0], [2.0, 2.0]])  # returns 2, 5, 0.5, 6, 4
    d = {"rewards": rewards, "observations": np.arange(5)[:, None], "metadata": {"x": 1}}
    top = tp.top_episodes(d, 0.4)
    assert top["observations"].ravel().tolist() == [1, 3]  # returns 5 and 6, in collection order
    assert top["metadata"] == {"x": 1}
    assert tp.top_episodes(d, 0.01)["observations"].ravel().tolist() == [3]  # at least one episode
    assert tp.top_episodes(d, 1.0)["observations"].ravel().tolist() == [0, 1, 2, 3, 4]


def test_curves_of_one_method_at_two_budgets_get_their_budget_in_the_label():
    lc = load_script("learning_curve")
    pts = lambda *its: [{"iteration": i} for i in its]  # noqa: E731
    curves = [
        {"method": "go-skill", "data_quality": "near-optimal", "points": pts(4000, 10000)},
        {"method": "go-skill", "data_quality": "near-optimal", "points": pts(8000, 20000)},
        {"method": "bc-floor", "data_quality": "near-optimal", "points": pts(1000, 10000)},
    ]
    assert [label for label, _ in lc.curve_labels(curves)] == [
        "go-skill (near-optimal, to 10000)", "go-skill (near-optimal, to 20000)", "bc-floor (near-optimal)",
    ]  # fmt: skip


def test_curve_plot_has_one_row_per_split_and_a_table_row_per_curve(tmp_path):
    """--plot: both splits' curves in one figure (a row of success and return panels per split), every curve a
    row of learning_curves.md with its success at each of its iterations and blanks elsewhere."""
    import matplotlib.pyplot as plt

    lc = load_script("learning_curve")
    paths = []
    for i, (method, quality, its) in enumerate(
        [("bc-floor", "near-optimal", (2000, 4000)), ("mtdt", "sub-optimal", (2000, 6000))]
    ):
        pts = [{"iteration": k, "success": 0.1 * (i + 1), "return": 100.0} for k in its]
        path = tmp_path / f"c{i}.json"
        path.write_text(json.dumps({"format_version": lc.CURVE_VERSION, "method": method,
                                    "data_quality": quality, "points": pts}))  # fmt: skip
        paths.append(str(path))
    lc.plot_curves(paths, str(tmp_path))
    assert plt.imread(tmp_path / "learning_curves.png").shape[0] == 2 * 4 * 120  # two rows of 4-inch panels
    rows = (tmp_path / "learning_curves.md").read_text().splitlines()
    assert rows[0] == "| success at iteration | 2000 | 4000 | 6000 |"
    assert rows[2:] == ["| bc-floor (near-optimal) | 0.100 | 0.100 |  |", "| mtdt (sub-optimal) | 0.200 |  | 0.200 |"]


def test_native_bf16_needs_the_instructions_not_onednns_word(monkeypatch):
    """oneDNN reports bf16 on any AVX-512 CPU and emulates it there at 0.3-0.6x fp32's speed (docs/results.md):
    bf16 autocast is taken only where the CPU has avx512_bf16 or AMX, and never where oneDNN says no."""
    cpu = torch.device("cpu")
    onednn = bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    monkeypatch.setattr(gu, "cpu_flags", lambda: {"avx512f", "avx512_vnni"})
    assert gu.native_bf16(cpu) is False
    for flag in ("avx512_bf16", "amx_bf16"):
        monkeypatch.setattr(gu, "cpu_flags", lambda flag=flag: {"avx512f", flag})
        assert gu.native_bf16(cpu) is onednn
