"""MTDiff-P, the planning variant of MTDiff (He et al., NeurIPS 2023): a prompt-conditioned diffusion planner.

Reads:  `<data-dir>/<task>.npz` through train_policy.py's pipeline (`prepare`, `make_prompts`: the same states,
        normalisation, return-to-go and prompts as the DT baselines).
Writes: `<output-dir>/policy.pt` (`"policy": "mtdiff-p"`, deployed by evaluate.py unchanged), `policy_last.pt`
        for --resume, `policy_<k>.pt` with --snapshot-every, TensorBoard logs in `runs/`.

Paper: He et al., "Diffusion Model is an Effective Planner and Data Synthesizer for Multi-Task Reinforcement
Learning", NeurIPS 2023 (Fig. 1, MTDiff-p); the authors' code github.com/tinnerhrhe/MTDiff (`models.Tasksmeta`,
`models.GaussianActDiffusion`, `datasets.RTGActDataset`, config/locomotion.py and its MTDiff-p test script), whose
values are the defaults below. The diffusion equations are DDPM's (Ho et al., 2020: Eq. 4, 7, 11, 14), DDIM's
(Song et al., 2021: Eq. 12, eta = 0) and classifier-free guidance (Ho & Salimans, 2021: Eq. 6).

    what is diffused   the next H actions x^0 = a_{t:t+H}  [H, A]   (GaussianActDiffusion: actions only)
    normalisation      states and actions min-max scaled to [-1, 1] over all tasks' data (SafeLimitsNormalizer)
    conditioning       the last C states s_{t-C+1:t} (zeros before the episode), the return condition
                       R_t = sum_{t' >= t} 0.99^{t'-t} r_t' / (500 - t), the discounted reward-to-go per step left
                       (RTGActDataset; a constant 9 at deployment), the task's prompt: K* (state, action) steps
                       of one of its best episodes
    denoiser           eps_theta(x^k, k | s, R, prompt): a causal transformer over the tokens
                       [k, R, prompt x K*, s x C, x^k x H], each scaled by the step embedding
    training           eps-prediction, Huber loss, the first action weighted x10, R dropped w.p. 0.2
    planning           x^K ~ N(0, I) -> x^0 by DDIM over --eval-denoise-steps (10; 0: the official 200-step DDPM
                       chain), guided by eps_u + w (eps_c - eps_u); the agent executes a_t = x^0[0] and replans
                       every step

Run:  python baselines/mtdiff_p.py --tasks mt10                      (the official sizes, a GPU job)
      python evaluate.py --policy-checkpoint checkpoints/policy.pt
"""

from __future__ import annotations

import copy
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Literal

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

import goskill_run as gr  # noqa: E402
import train_policy as tp  # noqa: E402
from goskill_env import resolve_tasks  # noqa: E402
from goskill_nn import CausalTransformer  # noqa: E402
from goskill_utils import (  # noqa: E402
    ACT_DIM,
    EPISODE_LEN,
    OBS_DIM,
    check_finite,
    cli,
    load_checkpoint,
    make_writer,
    print_rate,
    progress,
    require,
    require_counts,
    save_atomic,
)


@dataclass
class Args(tp.Args):
    """train_policy.py's flags (the shared ones keep their names) with the official MTDiff-p values."""

    exp_name: str = "mtdiff_p"
    """the name of this experiment (TensorBoard run name prefix)"""
    policy: Literal["mtdiff-p"] = "mtdiff-p"
    """fixed: the checkpoint's policy name (the checkpoint also names this file's Policy: train_policy.policy_source)"""
    n_layers: int = 4
    """transformer layers (official Tasksmeta: GPT2Config n_layer=4)"""
    n_heads: int = 2
    """attention heads (official: n_head=2)"""
    d_model: int = 256
    """transformer width (official: hidden_size=256)"""
    dropout: float = 0.1
    """dropout (official: resid_pdrop = attn_pdrop = 0.1)"""
    context_len: int = 2
    """C: states of history the plan is conditioned on, the current one last (official RTGActDataset seq_length=2)"""
    prompt_len: int = 20
    """K*: (state, action) steps of the prompt (official Tasksmeta: num_steps=20)"""
    lr: float = 2e-4
    """learning rate (official config learning_rate 2e-4)"""
    weight_decay: float = 0.0
    """weight decay (official: Adam, none)"""
    warmup_steps: int = 0
    """linear learning-rate warm-up (official: none)"""
    grad_clip: float = math.inf
    """gradient-norm clip (official: none, inf)"""
    batch_per_task: int = 32
    """sequences per task in each batch (official: batch_size 16 with one sequence per task per item, and
    gradient_accumulate_every 2: one step of 32 gives the same mean gradient)"""
    iters: int = 2_000_000
    """training iterations (official config n_train_steps 2e6)"""
    horizon: int = 32
    """H: actions diffused per training sequence (official config horizon 32)"""
    eval_horizon: int = 14
    """actions planned at deployment (official test_mtdiff_p.py: horizon=14); the causal denoiser's first
    eval_horizon outputs do not see the later actions, so a shorter plan is the same model"""
    n_diffusion_steps: int = 200
    """K: diffusion steps of training and of the full DDPM sampler (official n_diffusion_steps 200)"""
    eval_denoise_steps: int = 10
    """denoising steps at deployment: N > 0, DDIM with N evenly spaced steps (eta 0); 0, the full DDPM chain of
    --n-diffusion-steps (official). Each step is two forward passes (guidance) per env step: a 500-step episode
    costs 500 x 2N forwards, 10 000 at N = 10 and 200 000 for the 200-step chain (20x; scripts/mtdiff_sampler.sh
    runs both on the same positions); stored in the checkpoint, evaluate.py uses it"""
    discount: float = 0.99
    """the return condition's discount (official RTGActDataset discount 0.99)"""
    eval_return: float = 9.0
    """the return condition at deployment, every step (official test_mtdiff_p.py: evaluate_metaworld(9.))"""
    guidance: float = 1.2
    """classifier-free guidance weight w on the return condition (official test_mtdiff_p.py: guidance=1.2)"""
    noise_scale: float = 0.5
    """DDPM sampling: the posterior noise is multiplied by this (official default_sample_fn: 0.5 * randn)"""
    return_drop: float = 0.2
    """training: probability of dropping the return condition (official: Bernoulli(0.8) keep mask)"""
    action_weight: float = 10.0
    """loss weight of the first planned action, the executed one (official action_weight 10)"""
    ema_decay: float = 0.995
    """EMA of the weights, the deployed model (official ema_decay 0.995)"""
    ema_every: int = 10
    """EMA update interval in iterations (official update_ema_every 10)"""
    ema_start: int = 2000
    """before this iteration the EMA is a copy of the weights (official step_start_ema 2000)"""


# ----------------------------------------------------------------------------------------------
# Diffusion: schedule, forward process, one reverse step (DDPM and DDIM)
# ----------------------------------------------------------------------------------------------
def vp_schedule(n_steps: int, b_min: float = 0.1, b_max: float = 10.0) -> dict[str, torch.Tensor]:
    """The official `vp_beta_schedule` (the discretised VP-SDE, Song et al. 2021) and the DDPM quantities:
    alpha_k = exp(-b_min / K - (b_max - b_min) (2k - 1) / (2 K^2)), beta_k = 1 - alpha_k, k = 1..K."""
    k = torch.arange(1, n_steps + 1, dtype=torch.float64)
    alphas = torch.exp(-b_min / n_steps - 0.5 * (b_max - b_min) * (2 * k - 1) / n_steps**2)
    betas = 1 - alphas
    ab = torch.cumprod(alphas, 0)  # alpha-bar_k = prod_{i <= k} alpha_i
    ab_prev = torch.cat([torch.ones(1, dtype=ab.dtype), ab[:-1]])
    s = {
        "betas": betas,
        "alphas_cumprod": ab,
        "alphas_cumprod_prev": ab_prev,
        # Eq. 7: q(x^{k-1} | x^k, x^0) = N(coef1 x^0 + coef2 x^k, beta~_k I), beta~_k = (1 - ab_prev) beta_k / (1 - ab)
        "posterior_variance": betas * (1 - ab_prev) / (1 - ab),
        "posterior_mean_coef1": betas * ab_prev.sqrt() / (1 - ab),
        "posterior_mean_coef2": (1 - ab_prev) * alphas.sqrt() / (1 - ab),
    }
    return {name: v.float() for name, v in s.items()}


def q_sample(s: dict, x0: torch.Tensor, k: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Eq. 4: x^k = sqrt(ab_k) x^0 + sqrt(1 - ab_k) eps, per sample k [B] (0-based: index k is step k + 1)."""
    ab = s["alphas_cumprod"][k].view(-1, *[1] * (x0.dim() - 1))
    return ab.sqrt() * x0 + (1 - ab).sqrt() * noise


def predict_x0(s: dict, x: torch.Tensor, k: int, eps: torch.Tensor) -> torch.Tensor:
    """x^0 = (x^k - sqrt(1 - ab_k) eps) / sqrt(ab_k), clipped to the action box [-1, 1] (official clip_denoised)."""
    ab = s["alphas_cumprod"][k]
    return ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1, 1)


def ddpm_step(s: dict, x: torch.Tensor, k: int, eps: torch.Tensor, noise_scale: float) -> torch.Tensor:
    """Ancestral step x^k -> x^{k-1} (Eq. 11 through x^0): posterior mean of the clipped x^0 plus
    noise_scale * sqrt(beta~_k) z, no noise at the last step (k = 0)."""
    x0 = predict_x0(s, x, k, eps)
    mean = s["posterior_mean_coef1"][k] * x0 + s["posterior_mean_coef2"][k] * x
    if k == 0:
        return mean  # coef1 = 1, coef2 = 0: the clipped x^0 itself
    std = s["posterior_variance"][k].clamp_min(1e-20).sqrt()  # official: exp(0.5 * log(clamp(var, 1e-20)))
    return mean + noise_scale * std * torch.randn_like(x)


def ddim_step(s: dict, x: torch.Tensor, k: int, k_prev: int, eps: torch.Tensor) -> torch.Tensor:
    """DDIM Eq. 12, eta = 0: x^{k_prev} = sqrt(ab_prev) x^0 + sqrt(1 - ab_prev) eps', with eps' the noise
    that the clipped x^0 implies; k_prev = -1 (ab = 1) returns x^0."""
    ab = s["alphas_cumprod"][k]
    ab_prev = s["alphas_cumprod"][k_prev] if k_prev >= 0 else torch.ones_like(ab)
    x0 = predict_x0(s, x, k, eps)
    eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
    return ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps


def ddim_steps(n_diffusion: int, n_eval: int) -> list[int]:
    """n_eval evenly spaced step indices from K-1 down to 0 (both included)."""
    return torch.linspace(n_diffusion - 1, 0, n_eval).round().long().unique_consecutive().tolist()


# ----------------------------------------------------------------------------------------------
# Denoiser and planner
# ----------------------------------------------------------------------------------------------
@dataclass
class MTDiffConfig:
    """The planner's sizes and sampling settings (stored as the checkpoint's `model_args`)."""

    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM
    n_layers: int = 4
    n_heads: int = 2
    d_model: int = 256
    dropout: float = 0.1
    context_len: int = 2
    prompt_len: int = 20
    horizon: int = 32
    eval_horizon: int = 14
    n_diffusion_steps: int = 200
    eval_denoise_steps: int = 10
    eval_return: float = 9.0
    guidance: float = 1.2
    noise_scale: float = 0.5
    init: str = "gpt2"


def embed_mlp(inp: int, d: int) -> nn.Sequential:
    """The official prompt / state embedding: LayerNorm, Linear(2d), Mish, Linear(4d), Mish, Linear(d)."""
    return nn.Sequential(
        nn.LayerNorm(inp), nn.Linear(inp, 2 * d), nn.Mish(), nn.Linear(2 * d, 4 * d), nn.Mish(), nn.Linear(4 * d, d)
    )


class SinusoidalEmbedding(nn.Module):
    """Diffusion step k [B] -> [B, d]: sin and cos at geometric frequencies (official SinusoidalPosEmb)."""

    def __init__(self, d: int):
        super().__init__()
        half = d // 2
        self.register_buffer("freq", torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)), persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        arg = k.float()[:, None] * self.freq
        return torch.cat([arg.sin(), arg.cos()], -1)


class Policy(nn.Module):
    """eps_theta(x^k, k | states, return, prompt) and the planner that deploys it (forward)."""

    config_class = MTDiffConfig

    def __init__(self, cfg: MTDiffConfig):
        super().__init__()
        self.cfg = cfg
        # what evaluate.SeqAgent reads: K states of history, the action as token, actions out
        self.K, self.token_dim, self.max_timestep, self.output = cfg.context_len, cfg.act_dim, EPISODE_LEN, "action"
        d = cfg.d_model
        self.embed_step = nn.Sequential(SinusoidalEmbedding(d), nn.Linear(d, 2 * d), nn.Mish(), nn.Linear(2 * d, d))
        self.embed_return = nn.Sequential(
            nn.Linear(1, d), nn.Mish(), nn.Linear(d, 2 * d), nn.Mish(), nn.Linear(2 * d, d)
        )
        self.embed_prompt = embed_mlp(cfg.obs_dim + cfg.act_dim, d)
        self.embed_state = embed_mlp(cfg.obs_dim, d)
        self.embed_action = nn.Linear(cfg.act_dim, d)
        n_tokens = 2 + cfg.prompt_len + cfg.context_len + cfg.horizon
        self.pos = nn.Parameter(torch.zeros(1, n_tokens, d))
        self.embed_ln = nn.LayerNorm(d)
        # Deviation: stage 2's pre-LN block with a ReLU MLP of width 4d (official: HF GPT-2 blocks, Mish, 1024)
        self.transformer = CausalTransformer(
            cfg.n_layers, cfg.n_heads, d, cfg.dropout, n_tokens, positions=False, init=cfg.init
        )
        self.head = nn.Linear(d, cfg.act_dim)
        for name, v in vp_schedule(cfg.n_diffusion_steps).items():
            self.register_buffer(name, v, persistent=False)
        # the data's action limits as shift and half-range: a_n = (a - shift) / scale in [-1, 1] (set_action_limits)
        self.register_buffer("act_shift", torch.zeros(cfg.act_dim))
        self.register_buffer("act_scale", torch.ones(cfg.act_dim))

    def set_action_limits(self, shift: torch.Tensor, scale: torch.Tensor) -> None:
        self.act_shift.copy_(shift)
        self.act_scale.copy_(scale)

    def norm_actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.act_shift) / self.act_scale

    @property
    def schedule(self) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n) for n in vp_schedule(1)}

    def conditions(self, states, rtg, prompt_states, prompt_actions) -> tuple[torch.Tensor, ...]:
        """The condition tokens before the step scaling, the same at every denoising step of a plan (so planning
        embeds them once, not once per step and guidance half): states [B, C, S] (normalised), the return
        condition R_t [B], prompt [B, K*, S] (normalised) and [B, K*, A] (raw) -> (return [B, 1, d],
        prompt [B, K*, d], states [B, C, d])."""
        e_r = self.embed_return(rtg[:, None])[:, None]
        prompt = self.embed_prompt(torch.cat([prompt_states, self.norm_actions(prompt_actions)], -1))
        return e_r, prompt, self.embed_state(states)

    def denoise(self, x, k, keep, cond) -> torch.Tensor:
        """Noisy actions x [B, H', A] at steps k [B] -> predicted noise [B, H', A]. keep [B] (1: the return
        condition is given, 0: dropped), cond: `conditions(...)` of the same B rows."""
        e_k = self.embed_step(k)[:, None]  # [B, 1, d]
        e_r = cond[0] * keep.view(-1, 1, 1)  # [B, 1, d], zero when dropped
        tokens = torch.cat([e_k, e_r, cond[1], cond[2], self.embed_action(x)], 1)  # [B, n, d]
        # official Tasksmeta.forward: every token is scaled by the step embedding and shifted by the return's
        tokens = e_k * tokens + e_r + self.pos[:, : tokens.shape[1]]
        h = self.transformer(self.embed_ln(tokens))
        return self.head(h[:, -x.shape[1] :])  # the action tokens

    def loss(self, states, actions, rtg, prompt_states, prompt_actions, return_drop: float, action_weight: float):
        """Eq. 14 (eps-prediction), the official way: a Huber loss (delta 1, `statehuber`) per element,
        the first action weighted by action_weight, the return condition dropped w.p. return_drop; actions raw."""
        actions = self.norm_actions(actions)
        B, H, A = actions.shape
        k = torch.randint(0, self.cfg.n_diffusion_steps, (B,), device=actions.device)
        noise = torch.randn_like(actions)
        x = q_sample(self.schedule, actions, k, noise)
        keep = (torch.rand(B, device=actions.device) >= return_drop).float()
        eps = self.denoise(x, k, keep, self.conditions(states, rtg, prompt_states, prompt_actions))
        weight = torch.ones(H, A, device=actions.device)
        weight[0] = action_weight
        return (F.huber_loss(eps.float(), noise, reduction="none", delta=1.0) * weight).mean()

    @torch.no_grad()
    def plan(self, states, rtg, prompt_states, prompt_actions) -> torch.Tensor:
        """Sample a^{t:t+H'} [B, H', A] given the conditions: x^K ~ N(0, I) from torch's global RNG, then
        DDPM over all K steps or DDIM over cfg.eval_denoise_steps, each with classifier-free guidance
        eps = eps_u + w (eps_c - eps_u) (the conditional and unconditional passes batched)."""
        cfg, s = self.cfg, self.schedule
        B = states.shape[0]
        x = torch.randn(B, cfg.eval_horizon, cfg.act_dim, device=states.device)
        keep = torch.cat([torch.ones(B), torch.zeros(B)]).to(states.device)
        two = lambda v: torch.cat([v, v])
        cond = tuple(two(c) for c in self.conditions(states, rtg, prompt_states, prompt_actions))
        if cfg.eval_denoise_steps:
            steps = ddim_steps(cfg.n_diffusion_steps, cfg.eval_denoise_steps)
        else:
            steps = list(range(cfg.n_diffusion_steps - 1, -1, -1))
        for i, k in enumerate(steps):
            kk = torch.full((2 * B,), k, device=x.device)
            eps_c, eps_u = self.denoise(two(x), kk, keep, cond).chunk(2)
            eps = eps_u + cfg.guidance * (eps_c - eps_u)
            if cfg.eval_denoise_steps:
                x = ddim_step(s, x, k, steps[i + 1] if i + 1 < len(steps) else -1, eps)
            else:
                x = ddpm_step(s, x, k, eps, cfg.noise_scale)
        return x * self.act_scale + self.act_shift  # the last step's x^0 is clipped to [-1, 1]: within the limits

    def forward(self, hist: tuple, prompt: tuple, task=None) -> torch.Tensor:
        """Deployment (evaluate.SeqAgent): hist / prompt = (rtg, states, actions, timesteps) -> the planned
        first action [B, 1, A] (SeqAgent reads [:, -1]). Fewer than C states: zeros before, as in training.
        The return condition is the constant cfg.eval_return (official), not the history's return-to-go."""
        states = hist[1][:, -self.K :]
        rtg = states.new_full((states.shape[0],), self.cfg.eval_return)
        B, L, S = states.shape
        states = torch.cat([states.new_zeros(B, self.K - L, S), states], 1)  # [B, C, S]
        return self.plan(states, rtg, prompt[1], prompt[2])[:, :1]


# ----------------------------------------------------------------------------------------------
# Training data: (history states, next H actions, return condition, prompt) windows
# ----------------------------------------------------------------------------------------------
def limits(x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Min-max scaling to [-1, 1] per dimension (official SafeLimitsNormalizer) as the shift and scale of
    (x - shift) / scale: the centre and half the range; a constant dimension gets the range [v - 1, v + 1]."""
    # Deviation: official widens every dimension by 1 on each side once per constant one (its loop subtracts from
    # the whole mins / maxs); pooled MT10 states have 14 constant dimensions, which would squash the others 29x
    lo, hi = x.min(0), x.max(0)
    const = lo == hi
    lo, hi = np.where(const, lo - 1, lo), np.where(const, hi + 1, hi)
    return torch.as_tensor((hi + lo) / 2, dtype=torch.float32), torch.as_tensor((hi - lo) / 2, dtype=torch.float32)


def pooled_limits(data: dict, key: str) -> tuple[torch.Tensor, torch.Tensor]:
    """`limits` of one field pooled over all tasks' episodes (the official normaliser sees the whole dataset)."""
    return limits(np.concatenate([d[key].reshape(-1, d[key].shape[-1]) for d in data.values()]))


def return_condition(rewards: np.ndarray, discount: float) -> torch.Tensor:
    """R_t = sum_{t' >= t} discount^{t'-t} r_t' / (T - t) for every step of episodes rewards [E, T] (official
    RTGActDataset: discount_cumsum over the rest of the episode, divided by max_path_length - start, T = 500)."""
    g = np.zeros_like(rewards, dtype=np.float64)
    acc = np.zeros(rewards.shape[0])
    for t in range(rewards.shape[1] - 1, -1, -1):
        acc = rewards[:, t] + discount * acc
        g[:, t] = acc
    return torch.as_tensor(g / (rewards.shape[1] - np.arange(rewards.shape[1])), dtype=torch.float32)


class PlanSampler(tp.SequenceSampler):
    """train_policy's per-step arrays and prompts, cut the official way (RTGActDataset): a step t uniform in
    0..W-H-1 of a uniform episode of each task, the C states up to t (zeros before 0), the H actions from t;
    the sequences' "rtg" is the return condition (`return_condition`)."""

    def __init__(self, seqs: dict, prompts: dict, context_len: int, horizon: int, device):
        super().__init__(seqs, prompts, context_len, augment=False, device=device)
        self.H = horizon

    def sample(self, per_task: int, gen: torch.Generator):
        """-> states [B, C, S], actions [B, H, A], rtg [B], prompt states [B, K*, S], prompt actions [B, K*, A]."""
        dev, C, H = self.device, self.K, self.H
        task = torch.arange(self.n_tasks, device=dev).repeat_interleave(per_task)
        B = len(task)
        ep = self.ep_offset[task] + (torch.rand(B, generator=gen, device=dev) * self.ep_count[task]).long()
        t = torch.randint(0, self.W - H, (B,), generator=gen, device=dev)
        past = t[:, None] + torch.arange(1 - C, 1, device=dev)  # [B, C] steps t-C+1..t
        states = self.states[ep[:, None], past.clamp_min(0)] * (past >= 0)[..., None]  # zero-padded history
        actions = self.tokens[ep[:, None], t[:, None] + torch.arange(H, device=dev)]  # [B, H, A]
        pe = torch.randint(0, self.prompts["rtg"].shape[1], (B,), generator=gen, device=dev)
        return states, actions, self.rtg[ep, t], self.prompts["states"][task, pe], self.prompts["tokens"][task, pe]


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------
def check_args(args: Args) -> None:
    gr.check_policy_args(args)
    require_counts(("--horizon", args.horizon), ("--n-diffusion-steps", args.n_diffusion_steps))
    require_counts(("--ema-every", args.ema_every), ("--eval-horizon", args.eval_horizon))
    require_counts(("--eval-denoise-steps", args.eval_denoise_steps), ("--ema-start", args.ema_start), minimum=0)
    require(args.horizon < EPISODE_LEN, "--horizon", args.horizon, f"fewer than {EPISODE_LEN} steps")
    require(args.eval_horizon <= args.horizon, "--eval-horizon", args.eval_horizon, f"<= --horizon {args.horizon}")
    require(
        args.eval_denoise_steps <= args.n_diffusion_steps,
        "--eval-denoise-steps",
        args.eval_denoise_steps,
        f"0 (DDPM) or at most --n-diffusion-steps {args.n_diffusion_steps} (DDIM)",
    )
    require(args.d_model % 2 == 0, "--d-model", args.d_model, "an even width (sinusoidal step embedding)")
    require(0 <= args.return_drop < 1, "--return-drop", args.return_drop, "a probability in [0, 1)")
    require(0 <= args.ema_decay <= 1, "--ema-decay", args.ema_decay, "a decay in [0, 1]")
    require(args.noise_scale >= 0, "--noise-scale", args.noise_scale, "a scale >= 0")
    require(args.action_weight > 0, "--action-weight", args.action_weight, "a weight > 0")


def build_model(args: Args, obs_dim: int) -> Policy:
    names = ("n_layers", "n_heads", "d_model", "dropout", "context_len", "prompt_len", "horizon", "eval_horizon")
    names += ("n_diffusion_steps", "eval_denoise_steps", "eval_return", "guidance", "noise_scale", "init")
    return Policy(MTDiffConfig(obs_dim=obs_dim, act_dim=ACT_DIM, **{n: getattr(args, n) for n in names}))


@torch.no_grad()
def ema_step(ema: nn.Module, model: nn.Module, step: int, args: Args) -> None:
    """Official Trainer.step_ema, every --ema-every iterations: a copy before --ema-start, then
    ema <- decay * ema + (1 - decay) * weights."""
    if step % args.ema_every:
        return
    if step < args.ema_start:
        ema.load_state_dict(model.state_dict())
        return
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p, 1 - args.ema_decay)


def main(args: Args) -> None:
    check_args(args)
    tasks = resolve_tasks(args.tasks)
    last, device, amp, gen = gr.start_policy_run(args)
    # the DT baselines' per-step arrays, with the states min-max scaled (evaluate.py scales them the same way:
    # (s - obs_mean) / obs_std with the shift and scale as obs_mean and obs_std)
    run = tp.prepare(args, tasks, device, None, obs_stats=lambda data: pooled_limits(data, "observations"))
    # Deviation: the prompt of the DT baselines, the last K* steps of one of the task's best episodes; official:
    # K* = 20 consecutive steps from a random start in 0..149 of one of the task's expert demonstrations
    prompts = tp.make_prompts(run.seqs, args.prompt_len, args.prompt_top_episodes, None)
    seqs = {t: {**run.seqs[t], "rtg": return_condition(run.data[t]["rewards"], args.discount)} for t in tasks}
    sampler = PlanSampler(seqs, prompts, args.context_len, args.horizon, device)
    model = build_model(args, sampler.states.shape[-1]).to(device)
    model.set_action_limits(*(v.to(device) for v in pooled_limits(run.data, "actions")))
    ema = copy.deepcopy(model).eval()  # the deployed weights
    opt, sched = gr.make_optimizer(model, args)  # Deviation: AdamW with weight decay 0 (= official Adam)
    print(f"mtdiff-p: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters, {len(tasks)} tasks")
    step = 0
    if args.resume:  # the EMA in "model" (deployed), the trained weights in "online_model"
        step = gr.resume_policy(
            last=last, model=ema, opt=opt, sched=sched, gen=gen, args=args, tasks=tasks, skill_ck=None
        )
        model.load_state_dict(load_checkpoint(last, "policy")["online_model"])
    writer = make_writer(args, f"{args.exp_name}__{args.seed}__{int(time.time())}")
    ckpt = lambda step: gr.policy_checkpoint(
        model=ema, opt=opt, sched=sched, args=args, tasks=tasks, prompts=prompts,
        target_returns=prompts["target_return"], mean=run.mean, std=run.std, horizon=run.horizon, skill_ck=None,
        benchmark_seed=run.benchmark_seed, step=step,
        extra={"online_model": model.state_dict(), "generator": gen.get_state(), "torch_rng": torch.get_rng_state()},
    )  # fmt: skip
    save = gr.checkpoint_saver(ckpt, last, args)
    model.train()
    t0, start = time.time(), step
    bar = progress(range(start, args.iters), desc="mtdiff-p")
    for step in bar:
        with amp:
            loss = model.loss(*sampler.sample(args.batch_per_task, gen), args.return_drop, args.action_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        sched.step()
        ema_step(ema, model, step + 1, args)
        done = step + 1
        if step % args.log_every == 0 or done == args.iters:
            check_finite(loss, "mtdiff-p (diffusion loss)", step)
            writer.add_scalar("losses/diffusion_loss", loss.item(), step)
            writer.add_scalar("charts/iters_per_second", (done - start) / (time.time() - t0), step)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if gr.save_due(done, args):
            save(done)
    print_rate("mtdiff-p", args.iters - start, t0)
    save_atomic(ckpt(max(start, args.iters)), os.path.join(args.output_dir, "policy.pt"))
    print(f"wrote {os.path.join(args.output_dir, 'policy.pt')}")
    writer.close()


if __name__ == "__main__":
    cli(main, Args)
