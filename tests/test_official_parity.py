"""scripts/official_parity.py: the conversion of this project's data to the authors' episode and prompt format.

The conversion functions are pure numpy: these tests run without the authors' code and without transformers
(a subprocess checks that the script imports and shows --help with those modules blocked). They check the
round trip (episodes, rewards, per-episode returns, terminals) on a tiny synthetic dataset and on the tiny
collected one, and that the prompt set is the authors' choice (others/get_prompt.py: the ids its check_data()
prints, the 4 highest-return episodes of the split, highest first).

One test needs the authors' checkout (GOSKILL_OFFICIAL_DIR=<path>) and their requirements
(scripts/requirements-official.txt) and is skipped without them: a tiny training run through their classes,
then OfficialAgent against their own skill_dt_evaluate_episode_rtg on the same (synthetic) env, step by step.
"""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
from helpers import ACT_DIM, OBS_DIM, REPO, TASKS, TIMEOUT, assert_one_error_line, load_script, stage_cmd

import collect_sac as cs
import goskill_utils as gu

SCRIPT = REPO / "scripts" / "official_parity.py"


op = load_script("official_parity")

# per-episode reward of the synthetic data (constant over the episode): returns 500 x these
LEVELS = [3.0, 9.0, 1.0, 9.0, 5.0, 7.0, 2.0, 8.0]
# the authors' rule on LEVELS: highest return first, ties (the two 9s) in episode order
TOP4_NEAR = [1, 3, 7, 5]  # all 8 episodes ('expert')
TOP4_SUB = [1, 3, 0, 2]  # the first 4 ('medium': the first half)


def check_data_choice(trajectories, n=4):
    """others/get_prompt.py's check_data(), as the authors wrote it: (i, return) pairs sorted by return,
    reverse=True, the first 4 ids."""
    returns = [(i, np.sum(tr["rewards"])) for i, tr in enumerate(trajectories)]
    returns = sorted(returns, key=lambda x: x[1], reverse=True)
    return [returns[k][0] for k in range(n)]


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """<folder>/reach-v3.npz: 8 episodes of random states and actions, episode i's rewards LEVELS[i] + the
    same zero-sum wiggle (so the returns are exactly 500 * LEVELS[i], ties included), stored out of
    collection order."""
    folder = tmp_path_factory.mktemp("parity_data")
    n = len(LEVELS)
    rng = np.random.default_rng(0)
    d = gu.empty_episodes(n, 6)
    perm = rng.permutation(n)  # stored episode j was collected perm[j]-th
    d["collection_order"] = perm.astype(np.int64)
    d["observations"][:] = rng.standard_normal(d["observations"].shape).astype(np.float32)
    d["actions"][:] = rng.uniform(-1, 1, d["actions"].shape).astype(np.float32)
    wiggle = rng.integers(-4, 5, gu.EPISODE_LEN // 2) / 8  # exact in float32: the sums below are exact
    wiggle = np.concatenate([wiggle, -wiggle])
    d["rewards"][:] = (np.array(LEVELS)[perm][:, None] + wiggle).astype(np.float32)
    d["terminals"][:, 7] = perm % 2 == 1  # something to carry through
    d["timeouts"][:, -1] = True
    d["rand_vec"][:] = rng.uniform(size=(n, 6))
    gu.save_npz_atomic(str(folder / "reach-v3.npz"), d, cs.make_metadata("reach-v3", cs.Args()))
    return folder


def assert_round_trip(d: dict, trajs: list[dict]) -> None:
    n = d["rewards"].shape[0]
    assert len(trajs) == n
    for i, tr in enumerate(trajs):
        assert set(tr) == set(op.OFFICIAL_KEYS)
        assert tr["observations"].shape == tr["next_observations"].shape == (gu.EPISODE_LEN, OBS_DIM)
        assert tr["actions"].shape == (gu.EPISODE_LEN, ACT_DIM)
        assert tr["rewards"].shape == tr["terminals"].shape == (gu.EPISODE_LEN,)
        np.testing.assert_array_equal(tr["observations"], d["observations"][i, :-1])  # s_0..s_499
        np.testing.assert_array_equal(tr["next_observations"], d["observations"][i, 1:])  # s_1..s_500
        np.testing.assert_array_equal(tr["next_observations"][:-1], tr["observations"][1:])
        np.testing.assert_array_equal(tr["actions"], d["actions"][i])
        np.testing.assert_array_equal(tr["rewards"], d["rewards"][i])
        np.testing.assert_array_equal(tr["terminals"], d["terminals"][i])
        assert np.sum(tr["rewards"]) == pytest.approx(float(d["rewards"][i].sum(dtype=np.float64)), rel=1e-6)
    back = op.from_official_trajectories(trajs)
    for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
        assert back[key].dtype == d[key].dtype, key
        np.testing.assert_array_equal(back[key], d[key], err_msg=key)


@pytest.mark.parametrize("quality", ["near-optimal", "sub-optimal"])
def test_round_trip_and_prompts_synthetic(synthetic, quality):
    d = gu.load_datasets(str(synthetic), ["reach-v3"], quality)["reach-v3"]  # as the stages load it
    n = len(LEVELS) if quality == "near-optimal" else len(LEVELS) // 2
    assert d["rewards"].shape[0] == n
    trajs = op.to_official_trajectories(d)
    assert_round_trip(d, trajs)
    returns = np.array([np.sum(tr["rewards"], dtype=np.float64) for tr in trajs])
    np.testing.assert_array_equal(returns, 500 * np.array(LEVELS[:n]))  # collection order restored

    want = TOP4_NEAR if quality == "near-optimal" else TOP4_SUB
    assert op.official_prompt_ids(trajs) == want == check_data_choice(trajs)
    prompts = op.official_prompts(trajs)
    assert len(prompts) == 4
    for p, i in zip(prompts, want):
        assert set(p) == set(op.OFFICIAL_KEYS)
        for key in op.OFFICIAL_KEYS:
            np.testing.assert_array_equal(p[key], trajs[i][key])
            assert not np.shares_memory(p[key], trajs[i][key]), key  # their own copies, as get_prompt.py's .npy
    # their get_task_info: target return = the best prompt episode's return-to-go at t = 0
    assert max(float(np.cumsum(p["rewards"][::-1])[-1]) for p in prompts) == pytest.approx(500 * max(LEVELS[:n]))


def test_round_trip_collected(dataset):
    """The tiny collected dataset (scripted reach + push): every episode and return survives the round trip;
    the prompt set is the top-4 returns of each task."""
    data = gu.load_datasets(str(dataset), TASKS)
    for t in TASKS:
        d = data[t]
        trajs = op.to_official_trajectories(d)
        assert_round_trip(d, trajs)
        returns = d["rewards"].sum(1)
        ids = op.official_prompt_ids(trajs)
        assert ids == check_data_choice(trajs) == list(np.argsort(-returns, kind="stable")[:4])
        assert [float(np.sum(p["rewards"])) for p in op.official_prompts(trajs)] == [float(returns[i]) for i in ids]


def test_from_official_refuses_broken_episodes(synthetic):
    d = gu.load_datasets(str(synthetic), ["reach-v3"])["reach-v3"]
    trajs = [{k: np.array(v) for k, v in tr.items()} for tr in op.to_official_trajectories(d)]
    trajs[2]["next_observations"][10] += 1.0  # no longer one chain of states: s_11 != next(s_10)
    with pytest.raises(gu.GoSkillError, match="episode 2"):
        op.from_official_trajectories(trajs)
    trajs[2]["next_observations"][10] = trajs[2]["observations"][11]
    op.from_official_trajectories(trajs)  # repaired
    del trajs[3]["terminals"]
    with pytest.raises(gu.GoSkillError, match=r"episode 3: keys \['terminals'\]: missing"):
        op.from_official_trajectories(trajs)


@pytest.mark.slow
def test_script_imports_without_official_code(tmp_path):
    """With transformers, einops, einx, json5 and MTDT unimportable, the script loads, converts and shows
    --help; pointed at a folder that is not a checkout, it stops with one error line naming it."""
    blocked = ["transformers", "einops", "einx", "json5", "MTDT"]
    code = (
        "import sys, runpy\n"
        f"for m in {blocked!r}: sys.modules[m] = None\n"
        f"sys.argv = [{str(SCRIPT)!r}, '--help']\n"
        f"runpy.run_path({str(SCRIPT)!r}, run_name='__main__')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT, stdin=subprocess.DEVNULL
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for flag in ("--official-dir", "--extract-iters", "--policy-iters", "--horizon", "--context-len"):
        assert flag in proc.stdout
    proc = subprocess.run(
        stage_cmd("scripts/official_parity", ["--official-dir", tmp_path / "nothing", "--tasks", "reach"]),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        stdin=subprocess.DEVNULL,
    )
    assert_one_error_line(proc, "--official-dir", "nothing", "main_skill_dt.py")


# ----------------------------------------------------------------------------------------------
# with the authors' code (skipped without it)
# ----------------------------------------------------------------------------------------------
class FakeVecEnv:
    """Deterministic toy dynamics with their VecEnv's interface (reset() -> [N, S]; step(a) -> state, reward,
    done, infos) and, for this project's agents, the same dynamics stepped by hand."""

    def __init__(self, n: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.s0 = rng.standard_normal((n, OBS_DIM))
        self.W = rng.standard_normal((ACT_DIM, OBS_DIM)) * 0.05

    def reset(self):
        self.s = self.s0.copy()
        return self.s.copy()

    def step(self, action):
        self.s = self.s + np.tanh(np.asarray(action, np.float64) @ self.W)
        reward = 100.0 * (10.0 - np.linalg.norm(self.s[:, :3], axis=1))  # large: the return-to-go matters
        return self.s.copy(), reward, np.zeros(len(self.s), bool), [{}] * len(self.s)


@pytest.mark.skipif(
    not os.environ.get("GOSKILL_OFFICIAL_DIR"), reason="GOSKILL_OFFICIAL_DIR (the authors' checkout) not set"
)
def test_agent_matches_their_evaluation_loop(synthetic):
    """A tiny run of their training (synthetic data, 2 tasks), then their skill_dt_evaluate_episode_rtg and
    OfficialAgent on the same toy env: every call of their get_skill and get_action gets the same inputs
    (normalised states, skill codes, return-to-go, timesteps, decoder context) and returns the same output."""
    pytest.importorskip("transformers")
    import torch

    off = op.import_official(os.environ["GOSKILL_OFFICIAL_DIR"])
    from MTDT.evaluate.skill_dt_evaluate_fn import skill_dt_evaluate_episode_rtg

    one = gu.load_datasets(str(synthetic), ["reach-v3"])["reach-v3"]
    tasks = ["reach-v3", "push-v3"]
    data = {"reach-v3": one, "push-v3": {**one, "rewards": one["rewards"][::-1] * 0.5}}
    args = op.Args(
        official_dir=os.environ["GOSKILL_OFFICIAL_DIR"],
        n_layers=1,
        d_model=32,
        n_heads=2,
        extract_iters=20,
        policy_iters=10,
        context_len=4,
        prompt_len=3,
        warmup_steps=5,
        skill_batch_size=8,  # their per-skill resampling draws 8 x 2 tasks // 16 skills = 1 window per skill
        policy_batch_size=2,
        log_every=1000,
    )
    variant, _ = op.official_variant(off, args, "expert")
    run = op.train_official(off, args, data, tasks, variant)
    prompt = op.official_eval_prompt(off, run, tasks, variant)(1)  # their evaluation's one draw
    info = [run["train_info"][t] for t in tasks]
    targets = np.array([i["env_targets"][0] for i in info], np.float32)  # as their skill_dt_eval_vec_episodes
    scales = np.array([i["scale"] for i in info], np.float32)
    calls = []  # every call of their get_skill / get_action: (name, tensor inputs, output)

    def recorded(name, method):
        def call(*a, **kw):
            out = method(*a, **kw)
            calls.append((name, [x.clone() for x in a if torch.is_tensor(x)], out.clone()))
            return out

        return call

    for model, name in ((run["policy"], "get_skill"), (run["skill_model"], "get_action")):
        setattr(model, name, recorded(name, getattr(model, name)))  # shadows the method, for both loops
    env = FakeVecEnv(len(tasks))
    with torch.no_grad():
        their_return, _, their_skills = skill_dt_evaluate_episode_rtg(
            env,
            list(range(len(tasks))),
            OBS_DIM,
            ACT_DIM,
            run["policy"],
            run["skill_model"],
            max_ep_len=500,
            scale=scales,
            state_mean=np.array([i["state_mean"] for i in info], np.float32),
            state_std=np.array([i["state_std"] for i in info], np.float32),
            device="cpu",
            target_return=targets / scales,
            prompt=prompt,
        )
    theirs, calls[:] = list(calls), []
    agent = op.OfficialAgent(run["policy"], run["skill_model"], lambda n: prompt, tasks, run["train_info"], variant)
    agent.reset(tasks)
    obs, ret = env.reset(), np.zeros(len(tasks))
    for _ in range(500):
        obs, rew, _, _ = env.step(agent.act(obs))
        agent.observe(rew)
        ret += rew
    assert [c[0] for c in calls] == [c[0] for c in theirs] == (["get_skill"] + ["get_action"] * 10) * 50
    for (name, ins, out), (_, their_ins, their_out) in zip(calls, theirs):
        assert len(ins) == len(their_ins)
        for x, y in zip(ins, their_ins):  # states, skills, codes, return-to-go, timesteps / states, actions, skill
            assert x.dtype == y.dtype and torch.equal(x, y), name
        assert torch.equal(out, their_out), name
    ours = agent.skill_usage().numpy()
    assert min(len(set(o)) for o in ours) > 1  # the skill policy does switch skills
    counts = np.stack([np.bincount(ours[i], minlength=run["policy"].n_codebook) for i in range(len(tasks))])
    np.testing.assert_array_equal(counts, their_skills)
    np.testing.assert_allclose(ret, their_return, rtol=1e-5)


def test_official_agent_prompt_rules():
    """--eval-prompt per-task (their rule): one draw for the run, each env takes its task's row; per-episode: a
    draw of N per task at every reset, env j taking row task * N + j (its own draw). No authors' code needed:
    the draw is a stand-in whose rows say which call and row they are."""
    import types

    import torch

    tasks, calls = ["reach-v3", "push-v3"], []

    def draw(n):
        calls.append(n)
        rows = torch.arange(len(tasks) * n, dtype=torch.float32) + 100 * len(calls)
        return [rows[:, None], rows.long()]

    net = types.SimpleNamespace(skill_length=5, n_codebook=4, vq_size=3, eval=lambda: None)
    info = {t: {"env_targets": [1.0], "scale": 1.0, "state_mean": np.zeros(OBS_DIM), "state_std": np.ones(OBS_DIM)}
            for t in tasks}  # fmt: skip
    variant = {"no_state_normalize": False}
    envs = ["push-v3", "reach-v3", "push-v3"]
    agent = op.OfficialAgent(net, net, draw, tasks, info, variant)  # per-task, the default
    assert calls == [1]
    for _ in range(3):
        agent.reset(envs)
        assert agent.prompt[1].tolist() == [101, 100, 101]
    calls.clear()
    agent = op.OfficialAgent(net, net, draw, tasks, info, variant, eval_prompt="per-episode")
    assert calls == []
    agent.reset(envs)
    assert calls == [3] and agent.prompt[1].tolist() == [103, 101, 105]
    agent.reset(envs)
    assert calls == [3, 3] and agent.prompt[1].tolist() == [203, 201, 205]
    assert op.Args.eval_prompt == "per-task"
