"""MTDiff-P (baselines/mtdiff_p.py): the noise schedule and the reverse steps against hand-computed values, the
planner's sampling, the training windows, a tiny run deployed by evaluate.py, and a learning test on reach."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from helpers import ACT_DIM, OBS_DIM, assert_one_error_line, run_cli, run_stage, shared, with_flag
from test_learning import assert_beats_a_random_agent_on_reach

import train_policy as tp
from baselines import mtdiff_p as md


def test_vp_schedule_by_hand():
    """K = 2: alpha_k = exp(-0.1/2 - 9.9 (2k - 1) / 8), the DDPM posterior of Eq. 7 from them."""
    s = md.vp_schedule(2)
    a1, a2 = math.exp(-0.05 - 9.9 / 8), math.exp(-0.05 - 9.9 * 3 / 8)
    ab1, ab2 = a1, a1 * a2
    expected = {
        "betas": [1 - a1, 1 - a2],
        "alphas_cumprod": [ab1, ab2],
        "alphas_cumprod_prev": [1.0, ab1],
        "posterior_variance": [0.0, (1 - a2) * (1 - ab1) / (1 - ab2)],
        "posterior_mean_coef1": [1.0, (1 - a2) * math.sqrt(ab1) / (1 - ab2)],
        "posterior_mean_coef2": [0.0, (1 - ab1) * math.sqrt(a2) / (1 - ab2)],
    }
    for name, values in expected.items():
        torch.testing.assert_close(s[name], torch.tensor(values), msg=name)
    # the official K = 200: alpha-bar_K = exp(-(b_min + b_max) / 2) in closed form, betas increasing
    s = md.vp_schedule(200)
    assert math.isclose(s["alphas_cumprod"][-1].item(), math.exp(-5.05), rel_tol=1e-4)
    assert (s["betas"].diff() > 0).all() and s["betas"][0] > 0


def test_q_sample_by_hand():
    s = md.vp_schedule(2)
    x0, noise = torch.tensor([[0.5], [-1.0]]), torch.tensor([[1.0], [2.0]])
    ab = s["alphas_cumprod"]
    x = md.q_sample(s, x0, torch.tensor([0, 1]), noise)
    want = torch.tensor([[ab[0].sqrt() * 0.5 + (1 - ab[0]).sqrt()], [-ab[1].sqrt() + 2 * (1 - ab[1]).sqrt()]])
    torch.testing.assert_close(x, want)


def _hand_case():
    """A step from k = 1 (the second of K = 2) with a fixed fake eps: x^0 of the second element leaves [-1, 1]."""
    s = md.vp_schedule(2)
    x, eps = torch.tensor([[0.3, 0.9]]), torch.tensor([[0.2, -0.9]])
    a1, a2 = math.exp(-0.05 - 9.9 / 8), math.exp(-0.05 - 9.9 * 3 / 8)
    ab1, ab2 = a1, a1 * a2
    x0 = [(xi - math.sqrt(1 - ab2) * ei) / math.sqrt(ab2) for xi, ei in zip([0.3, 0.9], [0.2, -0.9])]
    assert x0[1] > 1  # the clip matters
    x0 = [max(-1.0, min(1.0, v)) for v in x0]
    return s, x, eps, x0, (a1, a2, ab1, ab2)


def test_ddpm_step_by_hand():
    s, x, eps, x0, (a1, a2, ab1, ab2) = _hand_case()
    c1, c2 = (1 - a2) * math.sqrt(ab1) / (1 - ab2), (1 - ab1) * math.sqrt(a2) / (1 - ab2)
    mean = torch.tensor([[c1 * x0[i] + c2 * xi for i, xi in enumerate([0.3, 0.9])]])
    torch.testing.assert_close(md.ddpm_step(s, x, 1, eps, noise_scale=0.0), mean)
    std = math.sqrt((1 - a2) * (1 - ab1) / (1 - ab2))
    torch.manual_seed(0)
    z = torch.randn(1, 2)
    torch.manual_seed(0)
    torch.testing.assert_close(md.ddpm_step(s, x, 1, eps, noise_scale=0.5), mean + 0.5 * std * z)
    # the last step (k = 0) is noiseless: the clipped x^0
    x0_last = ((x - (1 - ab1) ** 0.5 * eps) / ab1**0.5).clamp(-1, 1)
    torch.testing.assert_close(md.ddpm_step(s, x, 0, eps, noise_scale=1.0), x0_last)


def test_ddim_step_by_hand():
    s, x, eps, x0, (_, _, ab1, ab2) = _hand_case()
    eps2 = [(xi - math.sqrt(ab2) * x0[i]) / math.sqrt(1 - ab2) for i, xi in enumerate([0.3, 0.9])]
    want = torch.tensor([[math.sqrt(ab1) * x0[i] + math.sqrt(1 - ab1) * eps2[i] for i in range(2)]])
    torch.testing.assert_close(md.ddim_step(s, x, 1, 0, eps), want)
    torch.testing.assert_close(md.ddim_step(s, x, 1, -1, eps), torch.tensor([x0]))  # to alpha-bar = 1: x^0
    assert md.ddim_steps(200, 10)[0] == 199 and md.ddim_steps(200, 10)[-1] == 0 and len(md.ddim_steps(200, 10)) == 10
    assert md.ddim_steps(3, 3) == [2, 1, 0]


def _tiny_policy(**kw) -> md.Policy:
    cfg = dict(n_layers=1, n_heads=2, d_model=16, dropout=0.0, context_len=2, prompt_len=3, horizon=6)
    cfg.update(eval_horizon=4, n_diffusion_steps=8)
    cfg.update(kw)
    torch.manual_seed(0)
    return md.Policy(md.MTDiffConfig(**cfg)).eval()


def _deploy_inputs(B=3, L=1):
    g = torch.Generator().manual_seed(1)
    hist = (torch.rand(B, L, generator=g), torch.randn(B, L, OBS_DIM, generator=g), torch.zeros(B, L, ACT_DIM), None)
    prompt = (None, torch.randn(B, 3, OBS_DIM, generator=g), torch.rand(B, 3, ACT_DIM, generator=g) * 2 - 1, None)
    return hist, prompt


@pytest.mark.parametrize("ddim", [0, 3])
def test_planner_denoise_calls_shape_and_seed(ddim, monkeypatch):
    """One guided (conditional + unconditional, batched) denoiser call per step: K for DDPM, N for DDIM;
    the first planned action in [-1, 1] at [B, 1, A]; the same torch seed gives the same action."""
    policy = _tiny_policy(eval_denoise_steps=ddim)
    hist, prompt = _deploy_inputs()
    calls = []
    real = policy.denoise
    monkeypatch.setattr(
        policy, "denoise", lambda x, k, keep, cond: calls.append((x.shape[0], k[0].item())) or real(x, k, keep, cond)
    )
    torch.manual_seed(5)
    a = policy(hist, prompt)
    assert a.shape == (3, 1, ACT_DIM) and a.abs().max() <= 1
    n = ddim or 8
    assert [c[0] for c in calls] == [6] * n and calls[0][1] == 7 and calls[-1][1] == 0
    torch.manual_seed(5)
    torch.testing.assert_close(policy(hist, prompt), a)
    assert not torch.equal(policy(hist, prompt), a)  # another draw of x^K: another plan


def test_planner_embeds_the_conditions_once_with_the_same_plan():
    """plan() embeds the return, prompt and states once for all steps and both guidance halves; the plan is the
    one of a planner that embeds them again at every step from the inputs (DDIM 3 and DDPM)."""
    for ddim in (3, 0):
        policy = _tiny_policy(eval_denoise_steps=ddim).eval()
        hist, prompt = _deploy_inputs(L=2)
        rtg, states = hist[0][:, -1], hist[1][:, -policy.K :]
        two = lambda v: torch.cat([v, v])
        B, s = states.shape[0], policy.schedule
        torch.manual_seed(11)
        got = policy.plan(states, rtg, prompt[1], prompt[2])
        torch.manual_seed(11)
        x = torch.randn(B, policy.cfg.eval_horizon, ACT_DIM)
        keep = torch.cat([torch.ones(B), torch.zeros(B)])
        K = policy.cfg.n_diffusion_steps
        steps = md.ddim_steps(K, ddim) if ddim else list(range(K - 1, -1, -1))
        with torch.no_grad():
            for i, k in enumerate(steps):
                cond = policy.conditions(two(states), two(rtg), two(prompt[1]), two(prompt[2]))  # every step
                eps_c, eps_u = policy.denoise(two(x), torch.full((2 * B,), k), keep, cond).chunk(2)
                eps = eps_u + policy.cfg.guidance * (eps_c - eps_u)
                nxt = steps[i + 1] if i + 1 < len(steps) else -1
                x = md.ddim_step(s, x, k, nxt, eps) if ddim else md.ddpm_step(s, x, k, eps, policy.cfg.noise_scale)
        torch.testing.assert_close(got, x)


def test_planner_follows_the_guided_noise(monkeypatch):
    """A fake denoiser whose conditional and unconditional predictions differ: the plan of a one-step DDIM
    is x^0 from eps_u + w (eps_c - eps_u), i.e. the guidance weight and the return mask are wired."""
    policy = _tiny_policy(eval_denoise_steps=1, guidance=1.5)
    hist, prompt = _deploy_inputs(B=2)
    fake = lambda x, k, keep, cond: torch.full_like(x, 0.2) * keep.view(-1, 1, 1) - 0.1
    monkeypatch.setattr(policy, "denoise", fake)
    torch.manual_seed(3)
    x = torch.randn(2, 4, ACT_DIM)
    eps = -0.1 + 1.5 * 0.2  # eps_u = -0.1, eps_c = 0.1
    ab = policy.schedule["alphas_cumprod"][7]
    want = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1, 1)[:, :1]
    torch.manual_seed(3)
    torch.testing.assert_close(policy(hist, prompt), want)


def test_plan_sampler_windows():
    """History states up to t (zeros before the episode), the H actions from t, the return-to-go at t."""
    E, W, C, H = 3, 50, 3, 5
    step = torch.arange(W, dtype=torch.float32)
    seqs = {
        "a": {
            "rtg": step.repeat(E, 1) * 10,
            "states": step[None, :, None].repeat(E, 1, OBS_DIM) + 1,  # state of step t: t + 1
            "tokens": step[None, :, None].repeat(E, 1, ACT_DIM) * -1,
            "targets": step[None, :, None].repeat(E, 1, ACT_DIM),
            "stride": 1,
            "returns": torch.arange(E, dtype=torch.float32),
        }
    }
    prompts = tp.make_prompts(seqs, 2, 2, None)
    sampler = md.PlanSampler(seqs, prompts, C, H, "cpu")
    states, actions, rtg, p_states, p_actions = sampler.sample(400, torch.Generator().manual_seed(0))
    t = -actions[:, 0, 0]
    assert t.min() == 0 and t.max() == W - H - 1
    torch.testing.assert_close(rtg, t * 10)
    torch.testing.assert_close(actions[:, :, 0], -(t[:, None] + torch.arange(H)))
    want = (t[:, None] + torch.arange(1 - C, 1) + 1) * (t[:, None] + torch.arange(1 - C, 1) >= 0)
    torch.testing.assert_close(states[:, :, 0], want)
    assert p_states.shape == (400, 2, OBS_DIM) and p_actions.shape == (400, 2, ACT_DIM)


def official_discount_cumsum(x, gamma):  # RTGActDataset.discount_cumsum, transcribed
    x = x.squeeze(-1)
    out = np.zeros_like(x)
    out[:, -1] = x[:, -1]
    for t in reversed(range(x.shape[-1] - 1)):
        out[:, t] = x[:, t] + gamma * out[:, t + 1]
    return np.expand_dims(out, axis=-1)


def test_return_condition_is_the_authors():
    """R_t of every step = the official discounted reward-to-go from `start` divided by (max_path_length - start),
    max_path_length 500 (their MetaWorld training script, mtdiff_p_meta.py), read at rtg[:, 0] as
    RTGActDataset.__getitem__ does."""
    rewards = np.random.default_rng(0).uniform(0, 10, (3, 500))
    got = md.return_condition(rewards, 0.99)
    for start in (0, 1, 250, 499):
        want = official_discount_cumsum(rewards[:, start:, None], 0.99)[:, :32] / (500 - start)
        torch.testing.assert_close(got[:, start].double(), torch.as_tensor(want[:, 0, 0]), rtol=1e-6, atol=1e-6)
    # a constant reward r: R_0 = r (1 - 0.99^500) / (0.01 * 500), R_499 = r
    flat = md.return_condition(np.full((1, 500), 9.0), 0.99)
    assert math.isclose(flat[0, 0].item(), 9 * (1 - 0.99**500) / 5, rel_tol=1e-5) and flat[0, -1].item() == 9


def test_limits_map_the_data_to_plus_minus_one():
    """(x - shift) / scale spans [-1, 1] on every varying dimension; a constant one maps to 0, the others untouched."""
    x = np.stack([np.linspace(-3, 5, 9), np.full(9, 2.0), np.linspace(0, 1, 9)], 1)
    shift, scale = md.limits(x)
    z = (torch.as_tensor(x, dtype=torch.float32) - shift) / scale
    torch.testing.assert_close(z.min(0).values, torch.tensor([-1.0, 0.0, -1.0]))
    torch.testing.assert_close(z.max(0).values, torch.tensor([1.0, 0.0, 1.0]))
    torch.testing.assert_close(scale, torch.tensor([4.0, 1.0, 0.5]))


def test_plans_are_actions_within_the_data_limits():
    """The planner diffuses normalised actions and returns raw ones: a model whose action limits are [0, 2] plans
    within them (its clipped x^0 in [-1, 1], mapped back)."""
    cfg = md.MTDiffConfig(n_layers=1, d_model=16, context_len=2, prompt_len=2, horizon=4, eval_horizon=3)
    cfg.n_diffusion_steps, cfg.eval_denoise_steps = 10, 3
    model = md.Policy(cfg).eval()
    model.set_action_limits(torch.ones(ACT_DIM), torch.ones(ACT_DIM))
    torch.manual_seed(0)
    a = model.plan(torch.randn(5, 2, OBS_DIM), torch.ones(5), torch.randn(5, 2, OBS_DIM), torch.rand(5, 2, ACT_DIM))
    assert a.min() >= 0 and a.max() <= 2 and a.std() > 0
    assert {"act_shift", "act_scale"} <= set(model.state_dict())  # saved with the checkpoint


TINY_ARGS = (
    "--tasks reach,push --n-layers 1 --d-model 32 --n-heads 2 --context-len 2 --prompt-len 2 --horizon 4 "
    "--eval-horizon 3 --n-diffusion-steps 10 --eval-denoise-steps 3 --iters 20 --batch-per-task 4 "
    "--snapshot-every 10 --ema-start 0 --log-every 10 --no-cuda"
).split()


@pytest.mark.slow  # trains a baseline (the fast tier keeps its unit tests)
def test_train_and_evaluate(dataset, tmp_path):
    """A tiny run: policy.pt with every field of a policy checkpoint and the DDIM setting, snapshots, the EMA
    deployed; then evaluate.py deploys it unchanged."""
    run_stage("baselines/mtdiff_p", [*TINY_ARGS, "--data-dir", dataset, "--output-dir", tmp_path / "ck"], tmp_path)
    ck = torch.load(tmp_path / "ck" / "policy.pt", weights_only=True)
    fields = {"format_version", "kind", "model_args", "model", "tasks", "prompts", "target_returns", "return_scale"}
    fields |= {"obs_mean", "obs_std", "horizon", "benchmark_seed", "skill_set_id", "data_quality", "args", "step"}
    fields |= {"optimizer", "scheduler", "generator", "torch_rng", "online_model"}
    assert fields <= set(ck), sorted(fields - set(ck))
    assert ck["policy"] == "mtdiff-p" and ck["step"] == 20 and ck["tasks"] == ["reach-v3", "push-v3"]
    assert ck["model_args"]["eval_denoise_steps"] == 3 and ck["model_args"]["horizon"] == 4
    assert not all(torch.equal(ck["model"][k], ck["online_model"][k]) for k in ck["model"])  # EMA, not the weights
    assert {p.name for p in (tmp_path / "ck").glob("policy_*.pt")} == {"policy_10.pt", "policy_20.pt", "policy_last.pt"}
    # the states min-max scaled (shift and scale as obs_mean / obs_std, which evaluate.py applies), R_t the official
    assert ck["model_args"]["eval_return"] == 9.0 and torch.equal(ck["model"]["act_scale"], torch.ones(ACT_DIM))
    obs = np.concatenate(
        [np.load(dataset / f"{t}.npz")["observations"].reshape(-1, OBS_DIM) for t in ("reach-v3", "push-v3")]
    )
    z = (torch.as_tensor(obs, dtype=torch.float32) - ck["obs_mean"]) / ck["obs_std"]
    assert z.min() >= -1 - 1e-5 and z.max() <= 1 + 1e-5 and math.isclose(z.max().item(), 1, abs_tol=1e-5)
    policy, _ = tp.load_policy(str(tmp_path / "ck" / "policy.pt"))
    assert isinstance(policy, md.Policy) and policy.cfg.eval_denoise_steps == 3
    ev = ["--tasks", "reach-v3", "--episodes-per-task", "2", "--envs-per-task", "2", "--no-cuda"]
    ev += ["--policy-checkpoint", tmp_path / "ck" / "policy.pt", "--output-dir", tmp_path / "ev"]
    run_stage("evaluate", ev, tmp_path)
    res = json.loads((tmp_path / "ev" / "results.json").read_text())["tasks"]["reach-v3"]
    assert len(res["returns"]) == 2 and all(math.isfinite(r) for r in res["returns"])


@pytest.mark.slow  # trains a baseline (the fast tier keeps its unit tests)
def test_resume_is_exact(dataset, tmp_path):
    """10 iterations, then --resume to 20: the same EMA and trained weights as 20 in one go."""
    args = [*with_flag(TINY_ARGS, "--snapshot-every", "0"), "--save-every", "10", "--data-dir", dataset]
    run_stage("baselines/mtdiff_p", [*args, "--output-dir", tmp_path / "a"], tmp_path)
    run_stage("baselines/mtdiff_p", [*with_flag(args, "--iters", "10"), "--output-dir", tmp_path / "b"], tmp_path)
    run_stage("baselines/mtdiff_p", [*args, "--resume", "--output-dir", tmp_path / "b"], tmp_path)
    a, b = (torch.load(tmp_path / d / "policy.pt", weights_only=True) for d in "ab")
    for key in ("model", "online_model"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key


def test_bad_flag_is_one_error_line(tmp_path):
    proc = run_cli("baselines/mtdiff_p", ["--n-diffusion-steps", "10", "--eval-denoise-steps", "11"], tmp_path)
    assert_one_error_line(proc, "--eval-denoise-steps", "11")


LEARN_ARGS = (
    "--tasks reach,push --n-layers 1 --d-model 64 --n-heads 2 --context-len 2 --prompt-len 2 --horizon 8 "
    "--eval-horizon 4 --n-diffusion-steps 20 --eval-denoise-steps 4 --iters 2000 --batch-per-task 16 "
    "--dropout 0.0 --ema-start 1500 --log-every 500 --no-cuda"
).split()


@pytest.mark.slow
def test_trained_planner_beats_a_random_agent_on_reach(dataset, tmp_path_factory, tmp_path):
    """As test_learning.py's test for the other methods: the deployed planner's reach-v3 return vs uniform random
    actions on the same 10 evaluation positions."""

    def build(folder):
        run_stage("baselines/mtdiff_p", [*LEARN_ARGS, "--data-dir", dataset, "--output-dir", folder / "ck"], folder)

    ck = shared(tmp_path_factory, "learned_mtdiff_p", LEARN_ARGS, build) / "ck" / "policy.pt"
    assert_beats_a_random_agent_on_reach("mtdiff-p", ["--policy-checkpoint", ck], tmp_path)
