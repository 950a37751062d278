"""Stage 3 of GO-Skill: the skill-based high-level policy (and the flat DT baselines).

Reads:  `<data-dir>/<task>.npz` (goskill_utils.py's loader) and, for GO-Skill, the skill checkpoint
        written right after extraction (`checkpoints/skills_extract.pt`: its goal encoder and
        codebook are frozen from then on, so this stage may run while enhancement continues).
Writes: `<output-dir>/policy.pt` (and `policy_last.pt` for --resume), TensorBoard logs in `runs/`.

Paper: Sec. 3.2, Algorithm 2, Figure 3 (GO-Skill); Sec. 2, Eq. 1-2 (Prompt-DT baseline).

    every window s_{p:p+H} labelled with its skill by the frozen encoder + codebook
    (extract_skills.label_skills); a decision sequence takes the points T = o, o+H, o+2H, ...
    with the phase o drawn from 0..H-1 (official `augment: true`; --no-augment: o = 0)
    tokens  [prompt (r*, s*, z*) x K*,  (r_T, s_T, z_T) x K]          (Prompt-DT layout)
    at each state token s_T: logits over the M skills for z'_T       (Eq. 8)
    loss    cross-entropy (official code; --policy-loss ce), or the paper's focal loss
            -(1 - p)^gamma log p (Eq. 9; --policy-loss focal)

`--policy prompt-dt` and `--policy mtdt` are the flat baselines of the paper on the same data and
code path: the same transformer over (return-to-go, state, action) per env step, action MSE
(Eq. 2); MTDT without the prompt; `mh-prompt-dt` / `mh-mtdt` with one action head per task (the
paper's MH baselines). `--policy bc` is the floor: an MLP state -> action (CORL's BC), trained by the
same loop on the same batches. Prompts (all prompted policies) are the last K* decisions of one of
the task's best episodes, drawn anew for every sequence and every evaluation episode (Prompt-DT).

Builds on stage 2 (extract_skills.py): `label_skills` (the frozen encoder + codebook label every window),
`load_skill_model` and the state normalisation. Shared modules: the causal transformer (the skill decoder's
backbone too): goskill_nn.py; the optimiser, checkpoints, resume and the run's opening: goskill_run.py; task
names: goskill_env.py.

Run:  python train_policy.py --tasks mt10                       (paper defaults, a GPU job)
"""

from __future__ import annotations

import importlib
import os
import time
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from extract_skills import label_skills, load_skill_model
from goskill_env import resolve_tasks
from goskill_nn import CausalTransformer
from goskill_run import (
    check_policy_args,
    checkpoint_saver,
    make_optimizer,
    policy_checkpoint,
    resume_policy,
    save_due,
    start_policy_run,
)
from goskill_utils import (
    ACT_DIM,
    EPISODE_LEN,
    OBS_DIM,
    CheckpointError,
    build_from_checkpoint,
    check_finite,
    cli,
    load_checkpoint,
    load_datasets,
    make_writer,
    pooled_stats,
    print_rate,
    progress,
    report_peak_memory,
    require_obs_dim,
    save_atomic,
    top_episodes,
)


@dataclass
class PolicyConfig:
    """The sequence policy's sizes and switches, and the one place of their defaults (as
    extract_skills.SkillModelConfig: `Args` takes its defaults from here, `build_policy` names the fields back;
    stored in checkpoints as `model_args`)."""

    obs_dim: int = OBS_DIM
    token_dim: int = ACT_DIM  # the x of (r, s, x): the skill embedding (GO-Skill) or the action (DT)
    out_dim: int = ACT_DIM  # skill logits [M], a skill embedding [D] or an action [A]
    max_timestep: int = EPISODE_LEN
    n_layers: int = 6
    n_heads: int = 8
    d_model: int = 256
    dropout: float = 0.1
    context_len: int = 20
    prompt_len: int = 10
    use_prompt: bool = True
    output: str = "action"  # skill_index | skill_embedding | action
    n_task_heads: int = 1
    prompt_layernorm: bool = False
    init: str = "gpt2"


@dataclass
class BCConfig:
    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM
    hidden: int = 256
    n_layers: int = 3


@dataclass
class Args:
    exp_name: str = "train_policy"
    """the name of this experiment (TensorBoard run name prefix)"""
    seed: int = 1
    """seed of initialisation and batch sampling"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when available"""
    bf16: bool = True
    """bf16 autocast of training on CUDA and on CPUs with native bf16 (AMX / avx512_bf16); --no-bf16: fp32"""
    track: bool = False
    """mirror the TensorBoard logs to Weights & Biases (`pip install wandb`; project $WANDB_PROJECT or go-skill)"""
    output_dir: str = "checkpoints"
    """folder for `policy.pt`"""
    data_dir: str = "data"
    """folder with `<task>.npz` from collect_sac.py"""
    skill_checkpoint: str = "checkpoints/skills_extract.pt"
    """skill model after extraction (frozen encoder + codebook); unused by the DT baselines"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train, ml45-test) or a comma list of task names"""
    data_quality: Literal["near-optimal", "sub-optimal"] = "near-optimal"
    """near-optimal: all data; sub-optimal: the first 50 % of each task's transitions"""

    policy: Literal["go-skill", "prompt-dt", "mtdt", "mh-prompt-dt", "mh-mtdt", "bc"] = "go-skill"
    """go-skill: skill-based policy; prompt-dt / mtdt: the flat baselines (action MSE per env step); mh-*: the
    same with one action head per task (paper's MH baselines); bc: an MLP state -> action (the floor)"""
    n_layers: int = PolicyConfig.n_layers
    """transformer layers (Table 4)"""
    n_heads: int = PolicyConfig.n_heads
    """attention heads"""
    d_model: int = PolicyConfig.d_model
    """transformer width"""
    dropout: float = PolicyConfig.dropout
    """dropout"""
    context_len: int = PolicyConfig.context_len
    """K: decision points (GO-Skill) or env steps (DT baselines) of history"""
    prompt_len: int = PolicyConfig.prompt_len
    """K*: prompt length in the same units"""
    prompt_top_episodes: int = 5
    """prompts are the last K* decisions of one of the task's this many best-return episodes, drawn anew for
    every training sequence and every evaluation episode (Prompt-DT's stochastic prompt)"""
    augment: bool = True
    """GO-Skill: phase augmentation, decision sequences at every offset 0..H-1 (official `augment: true`);
    --no-augment: decision points at 0, H, 2H, ... only (the paper's text)"""
    windows_past_end: bool = False
    """GO-Skill's training windows of K decisions may run past the episode end, cut short there (15 % at K = 10);
    off (default): never (official r_blank = 0). The flat DTs' windows always may (Prompt-DT's get_batch)"""
    bc_hidden: int = BCConfig.hidden
    """--policy bc: hidden width of the MLP"""
    bc_layers: int = BCConfig.n_layers
    """--policy bc: hidden layers of the MLP"""
    return_scale: float = 1000.0
    """return-to-go is divided by this"""
    policy_loss: Literal["ce", "focal"] = "ce"
    """GO-Skill's skill classification loss: ce, cross-entropy (what the official trainer computes; a deviation
    from the paper's text, docs/implementation.md item 16); focal, Eq. 9 with --focal-gamma (the paper, Table 2)"""
    focal_gamma: float = 2.0
    """--policy-loss focal: focusing parameter gamma of Eq. 9 (0 = cross-entropy)"""
    prompt_layernorm: bool = PolicyConfig.prompt_layernorm
    """the input LayerNorm also covers the prompt tokens; off (default): the history tokens only (official
    GO-Skill and Prompt-DT code)"""
    init: Literal["gpt2", "torch"] = PolicyConfig.init
    """gpt2: transformer-block Linear weights N(0, 0.02), biases 0 (official, HF GPT-2); torch: PyTorch's default"""
    lr: float = 3e-4
    """AdamW learning rate"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    warmup_steps: int = 5000
    """linear learning-rate warm-up"""
    grad_clip: float = 1.0
    """gradient-norm clip"""
    batch_per_task: int = 8
    """sequences per task in each batch (Table 4)"""
    iters: int = 70_000
    """training iterations (GO-Skill: 7e4, in parallel with enhancement; baselines: 1e5 in the paper)"""
    log_every: int = 100
    """TensorBoard interval"""
    save_every: int = 5000
    """write `policy_last.pt` for --resume every this many iterations"""
    resume: bool = False
    """continue from `<output-dir>/policy_last.pt`"""
    snapshot_every: int = 0
    """also write `policy_<iteration>.pt` every this many iterations, for learning curves
    (scripts/learning_curve.py); 0: none. Training is the same with and without"""
    top_fraction: float = 1.0
    """train on each task's best this fraction of episodes by return (`--policy bc --top-fraction 0.1`:
    filtered BC, the standard floor on mixed-quality data); 1.0: every episode"""


# ----------------------------------------------------------------------------------------------
# Data: trajectories as (return-to-go, state, token) sequences
# ----------------------------------------------------------------------------------------------
def returns_to_go(rewards: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Undiscounted sum of rewards from each start to the episode's end: [E, 500], [L] -> [E, L]."""
    tail = np.cumsum(rewards[:, ::-1], axis=1, dtype=np.float64)[:, ::-1]  # tail[:, t] = sum_{t' >= t} r_t'
    return tail[:, starts].astype(np.float32)


def build_sequences(
    kind: str, data: dict, skill_model, obs_mean: torch.Tensor, obs_std: torch.Tensor, return_scale: float, horizon: int
) -> dict:
    """One task's episodes -> per-position arrays that the sampler cuts decision sequences from.

    GO-Skill (Sec. 3.2 "Dataset Preprocessing"): every window s_{p:p+H} (stride 1, p = 0..500-H) is
    labelled by the frozen encoder + codebook; a decision sequence takes every H-th position from an
    offset (phase augmentation, `SequenceSampler`). target = skill index (token = its codebook
    embedding, looked up at sampling), or the embedding itself for a continuous-skill checkpoint.
    DT baselines and BC: every env step, token = target = action, stride 1.
    Returns rtg [E, W] (scaled), states [E, W, S] (normalised), tokens [E, W, X] or None (looked up),
    targets [E, W] or [E, W, X], stride, episode returns [E].
    """
    obs = torch.as_tensor(data["observations"])
    if kind == "go-skill":
        starts = np.arange(0, EPISODE_LEN - horizon + 1)
        idx, emb = label_skills(
            skill_model,
            obs,
            torch.as_tensor(data["actions"]),
            torch.as_tensor(starts),
            embeddings=not skill_model.use_vq,
        )
        tokens, targets, stride = (None, idx, horizon) if skill_model.use_vq else (emb, emb, horizon)
    else:
        starts = np.arange(EPISODE_LEN)
        tokens = targets = torch.as_tensor(data["actions"])
        stride = 1
    states = obs[:, starts]
    states.sub_(obs_mean).div_(obs_std)  # in place: one copy of the observations, not three
    return {
        "rtg": torch.as_tensor(returns_to_go(data["rewards"], starts)) / return_scale,
        "states": states,
        "tokens": None if tokens is None else tokens.float(),
        "targets": targets,
        "stride": stride,
        "returns": torch.as_tensor(data["rewards"].sum(1)),
    }


def make_prompts(seqs: dict[str, dict], prompt_len: int, top: int, token_table: torch.Tensor | None) -> dict:
    """Per task: the last K* decisions of each of its `top` best-return episodes (Prompt-DT's stochastic
    prompt, official `stochastic_prompt: true`); a batch or an evaluation episode draws one of them.

    Decisions sit on the deployment grid 0, H, 2H, ... (stride 1 for the DT baselines). Returns tensors
    stacked over tasks: rtg [N, top, K*], states [N, top, K*, S], tokens [N, top, K*, X],
    timesteps [N, top, K*], and target_return [N] (the best episode's return: the evaluation's default).
    """
    out = {k: [] for k in ("rtg", "states", "tokens", "timesteps", "target_return")}
    for s in seqs.values():
        stride, W = s["stride"], s["rtg"].shape[1]
        n_dec = (W - 1) // stride + 1
        k = torch.arange(max(0, n_dec - prompt_len), n_dec)  # decision indices of the tail
        pos = stride * k
        best = torch.argsort(s["returns"], descending=True)[:top]
        best = torch.cat([best, best[:1].repeat(top - len(best))])  # fewer episodes than `top`
        tokens = s["tokens"][best][:, pos] if s["tokens"] is not None else token_table[s["targets"][best][:, pos]]
        out["rtg"].append(s["rtg"][best][:, pos])
        out["states"].append(s["states"][best][:, pos])
        out["tokens"].append(tokens.float())
        out["timesteps"].append(k.repeat(top, 1))
        out["target_return"].append(s["returns"][best[0]])
    return {k: torch.stack(v) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------
class SeqPolicy(nn.Module):
    """Prompt-DT-style causal transformer over [prompt (r*, s*, x*) x K*, (r, s, x) x K] (Eq. 1, 8).

    x is the skill embedding (GO-Skill) or the action (DT). The output at each history state token
    is: skill logits [M] (GO-Skill), a skill embedding [D] (continuous-skill ablation) or an action [A].
    The prompt has its own embeddings (as Prompt-DT's code). n_task_heads > 1: one output head per task
    (the paper's MH-MTDT / MH-Prompt-DT baselines), chosen by the task index.
    """

    config_class = PolicyConfig

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        obs_dim, token_dim, d_model, max_timestep = cfg.obs_dim, cfg.token_dim, cfg.d_model, cfg.max_timestep
        self.prompt_layernorm = cfg.prompt_layernorm
        self.use_prompt, self.output, self.K = cfg.use_prompt, cfg.output, cfg.context_len
        self.token_dim, self.max_timestep, self.out_dim = token_dim, max_timestep, cfg.out_dim
        self.n_task_heads = cfg.n_task_heads
        self.embed_rtg, self.embed_state = nn.Linear(1, d_model), nn.Linear(obs_dim, d_model)
        self.embed_token, self.embed_time = nn.Linear(token_dim, d_model), nn.Embedding(max_timestep, d_model)
        if cfg.use_prompt:
            self.prompt_rtg, self.prompt_state = nn.Linear(1, d_model), nn.Linear(obs_dim, d_model)
            self.prompt_token, self.prompt_time = nn.Linear(token_dim, d_model), nn.Embedding(max_timestep, d_model)
        self.embed_ln = nn.LayerNorm(d_model)
        n_tokens = 3 * (cfg.context_len + cfg.prompt_len * cfg.use_prompt)
        self.transformer = CausalTransformer(cfg.n_layers, cfg.n_heads, d_model, cfg.dropout, n_tokens, init=cfg.init)
        self.head = nn.Linear(d_model, cfg.out_dim * cfg.n_task_heads)

    @staticmethod
    def embed(layers, rtg, states, tokens, timesteps):
        """[B, L], [B, L, S], [B, L, X], [B, L] -> interleaved [B, 3L, d] as (r_1, s_1, x_1, r_2, ...)."""
        e_rtg, e_state, e_token, e_time = layers
        tt = e_time(timesteps)
        seq = torch.stack([e_rtg(rtg[..., None]) + tt, e_state(states) + tt, e_token(tokens) + tt], 2)  # [B, L, 3, d]
        return seq.flatten(1, 2)

    def forward(self, hist: tuple, prompt: tuple | None = None, task: torch.Tensor | None = None) -> torch.Tensor:
        """hist / prompt = (rtg, states, tokens, timesteps), task [B]; -> prediction at every history state token
        [B, L, out]."""
        x = self.embed((self.embed_rtg, self.embed_state, self.embed_token, self.embed_time), *hist)
        n_prompt = 0
        if self.use_prompt:
            p = self.embed((self.prompt_rtg, self.prompt_state, self.prompt_token, self.prompt_time), *prompt)
            n_prompt = p.shape[1]
            # official (GO-Skill's and Prompt-DT's code): the LayerNorm covers the history, not the prompt
            x = self.embed_ln(torch.cat([p, x], 1)) if self.prompt_layernorm else torch.cat([p, self.embed_ln(x)], 1)
        else:
            x = self.embed_ln(x)
        h = self.transformer(x)
        out = self.head(h[:, n_prompt + 1 :: 3])  # the state tokens of the history: [B, L, out * heads]
        if self.n_task_heads > 1:  # MH baselines: the head of each sequence's task
            B, L = out.shape[:2]
            out = out.view(B, L, self.n_task_heads, self.out_dim)[torch.arange(B, device=out.device), :, task]
        return torch.tanh(out) if self.output == "action" else out


class BCPolicy(nn.Module):
    """The behaviour-cloning floor (CORL's BC): an MLP from the (normalised) state to the action, no task id,
    no prompt. It takes the same batches as the sequence policies and predicts at every history position."""

    config_class = BCConfig

    def __init__(self, cfg: BCConfig):
        super().__init__()
        self.cfg = cfg
        self.output, self.K, self.use_prompt = "action", 1, False
        self.token_dim, self.max_timestep = cfg.act_dim, EPISODE_LEN
        dims = [cfg.obs_dim] + [cfg.hidden] * cfg.n_layers
        layers = [m for i in range(cfg.n_layers) for m in (nn.Linear(dims[i], dims[i + 1]), nn.ReLU())]
        self.net = nn.Sequential(*layers, nn.Linear(cfg.hidden, cfg.act_dim))

    def forward(self, hist: tuple, prompt=None, task=None) -> torch.Tensor:
        return torch.tanh(self.net(hist[1]))  # states [B, L, S] -> actions [B, L, A]


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 9: FL = -(1 - p_t)^gamma log p_t, per element; gamma = 0 is cross-entropy."""
    logp = F.log_softmax(logits.float(), -1).gather(-1, target[..., None]).squeeze(-1)
    return -((1 - logp.exp()) ** gamma) * logp


def policy_loss(model: nn.Module, pred: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Per-position loss [B, L]: focal loss on skill indices, or squared L2 on embeddings / actions (Eq. 2)."""
    if model.output == "skill_index":
        return focal_loss(pred, target, gamma)
    return (pred.float() - target).pow(2).sum(-1)


class SequenceSampler:
    """All tasks' sequences on one device; windows of K decisions with their prompts, by vectorised indexing.

    A window is K consecutive decisions p = o + stride * k of one episode. Phase augmentation (official
    `augment: true`): the offset o is drawn from 0..stride-1 at every sample, so GO-Skill's policy sees
    decision sequences at every phase of the H-step grid; augment=False keeps o = 0 (the paper's text).
    The first decision of a window is uniform in -(K-1)..n-1 of the episode's n decisions (short at both ends,
    the missing steps padding); past_end=False: in -(K-1)..n-K, every window ends inside (the authors' r_blank 0).
    """

    def __init__(
        self, seqs: dict[str, dict], prompts: dict, K: int, augment: bool, device,
        token_table: torch.Tensor | None = None, past_end: bool = True,
    ):  # fmt: skip
        first = next(iter(seqs.values()))
        cat = lambda k: torch.cat([s[k] for s in seqs.values()]).to(device)
        self.rtg, self.states, self.targets = cat("rtg"), cat("states"), cat("targets")
        self.tokens = cat("tokens") if first["tokens"] is not None else None
        self.token_table = token_table.to(device).float() if token_table is not None else None
        counts = torch.tensor([len(s["rtg"]) for s in seqs.values()])
        self.ep_offset, self.ep_count = (torch.cumsum(counts, 0) - counts).to(device), counts.to(device)
        self.prompts = {k: v.to(device) for k, v in prompts.items() if k != "target_return"}
        self.stride, self.W = first["stride"], self.rtg.shape[1]
        self.n_offsets = self.stride if augment else 1
        self.n_tasks, self.K, self.device, self.past_end = len(seqs), K, device, past_end

    def sample(self, per_task: int, gen: torch.Generator, only: int | None = None):
        """-> hist (rtg [B, K], states [B, K, S], tokens [B, K, X], timesteps [B, K]), prompt (the same, K*),
        targets [B, K(, X)], mask [B, K] (False = padding), task [B]. `only`: task index -> that task's
        sequences alone (HarmoDT's one task per iteration)."""
        dev, K = self.device, self.K
        if only is None:
            task = torch.arange(self.n_tasks, device=dev).repeat_interleave(per_task)
        else:
            task = torch.full((per_task,), only, device=dev)
        B = len(task)
        ep = self.ep_offset[task] + (torch.rand(B, generator=gen, device=dev) * self.ep_count[task]).long()
        off = torch.randint(0, self.n_offsets, (B,), generator=gen, device=dev)
        n_dec = (self.W - 1 - off) // self.stride + 1  # decisions on this offset's grid
        # first decision of the window in [-(K-1), n_dec-1] (past_end=False: [-(K-1), n_dec-K]), clipped to the
        # episode: short histories at the start
        n_starts = n_dec + K - 1 if self.past_end else n_dec
        si = (torch.rand(B, generator=gen, device=dev) * n_starts).long() - (K - 1)
        start, length = si.clamp_min(0), torch.minimum(si + K, n_dec) - si.clamp_min(0)
        ar = torch.arange(K, device=dev)
        k = torch.minimum(start[:, None] + ar, n_dec[:, None] - 1)  # [B, K] decision index (= timestep)
        pos = off[:, None] + self.stride * k  # [B, K] position in the per-window arrays
        mask = ar[None] < length[:, None]  # positions >= length are padding (masked in the loss)
        targets = self.targets[ep[:, None], pos]
        tokens = self.tokens[ep[:, None], pos] if self.tokens is not None else self.token_table[targets]
        hist = (self.rtg[ep[:, None], pos], self.states[ep[:, None], pos], tokens, k)
        # prompt: the tail of one of the task's best episodes, drawn per sequence
        pe = torch.randint(0, self.prompts["rtg"].shape[1], (B,), generator=gen, device=dev)
        prompt = tuple(self.prompts[key][task, pe] for key in ("rtg", "states", "tokens", "timesteps"))
        return hist, prompt, targets, mask, task


# ----------------------------------------------------------------------------------------------
# Checkpoint helpers used by evaluate.py and finetune_ml45.py
# ----------------------------------------------------------------------------------------------
def policy_class(ck: dict, path: str) -> type:
    """The class of a policy checkpoint: this file's SeqPolicy / BCPolicy, or the class of the module the
    checkpoint names (`policy_source`), imported by name (importlib)."""
    module, name = ck.get("policy_module"), ck.get("policy_class")
    try:
        if module in (__name__, "train_policy"):
            cls = {"SeqPolicy": SeqPolicy, "BCPolicy": BCPolicy}[name]
        else:
            cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"{path}: field 'policy_module': {module}.{name} is not an importable policy class ({e!r})"
        ) from None
    if not (isinstance(cls, type) and issubclass(cls, nn.Module) and hasattr(cls, "config_class")):
        raise CheckpointError(f"{path}: field 'policy_class': {module}.{name} is not a policy (no config_class)")
    return cls


def load_policy(path: str, device="cpu") -> tuple[nn.Module, dict]:
    ck = load_checkpoint(path, "policy")
    model = build_from_checkpoint(policy_class(ck, path), ck, path)
    model.to(device).eval()
    return model, ck


@dataclass
class PolicyData:
    """What a policy run trains on (`prepare`): the datasets, the frozen skill model (GO-Skill) and its
    checkpoint, every episode's decision sequence, the state normalisation and the decision stride H."""

    data: dict
    skill_model: nn.Module | None
    skill_ck: dict | None
    seqs: dict
    mean: torch.Tensor
    std: torch.Tensor
    horizon: int
    benchmark_seed: int


def prepare(args, tasks: list[str], device, skill_ck_path: str | None, obs_stats=None) -> PolicyData:
    """Data, frozen skill model and sequences for a policy run; the skill model must be of this data.
    obs_stats: data -> (shift, scale) of the states for a policy without a skill model (default: the pooled
    mean and std)."""
    data = load_datasets(args.data_dir, tasks, args.data_quality)
    if args.top_fraction < 1.0:
        data = {t: top_episodes(d, args.top_fraction) for t, d in data.items()}
    skill_model, skill_ck = None, None
    if args.policy == "go-skill":
        skill_model, skill_ck = load_skill_model(skill_ck_path, device)
        require_obs_dim(skill_ck, skill_ck_path, data)
        mean, std = skill_model.obs_mean.cpu(), skill_model.obs_std.cpu()
    else:
        mean, std = obs_stats(data) if obs_stats is not None else pooled_stats(data)[:2]
    horizon = skill_model.H if skill_model is not None else 1
    seqs = {
        t: build_sequences(
            kind=args.policy, data=data[t], skill_model=skill_model, obs_mean=mean, obs_std=std,
            return_scale=args.return_scale, horizon=horizon,
        )
        for t in tasks
    }  # fmt: skip
    benchmark_seed = data[tasks[0]]["metadata"]["benchmark_seed"]
    if skill_ck is not None and skill_ck["benchmark_seed"] != benchmark_seed:
        raise CheckpointError(
            f"{skill_ck_path}: field 'benchmark_seed': expected {benchmark_seed} "
            f"(the data), found {skill_ck['benchmark_seed']}"
        )
    return PolicyData(
        data=data, skill_model=skill_model, skill_ck=skill_ck, seqs=seqs, mean=mean, std=std, horizon=horizon,
        benchmark_seed=benchmark_seed,
    )  # fmt: skip


def token_table_of(skill_model) -> torch.Tensor | None:
    """Skill index -> token: the frozen codebook (discrete skills), else None (tokens stored)."""
    return skill_model.codebook.detach().float().cpu() if skill_model is not None and skill_model.use_vq else None


def build_policy(args, skill_model, obs_dim: int, max_timestep: int, n_tasks: int) -> nn.Module:
    if args.policy == "bc":
        return BCPolicy(BCConfig(obs_dim=obs_dim, act_dim=ACT_DIM, hidden=args.bc_hidden, n_layers=args.bc_layers))
    if args.policy == "go-skill":
        token_dim = skill_model.cfg.skill_dim
        output = "skill_index" if skill_model.use_vq else "skill_embedding"
        out_dim = skill_model.M if skill_model.use_vq else token_dim
    else:
        token_dim, out_dim, output = ACT_DIM, ACT_DIM, "action"
    derived = dict(
        obs_dim=obs_dim, token_dim=token_dim, out_dim=out_dim, max_timestep=max_timestep, output=output,
        use_prompt=args.policy in ("go-skill", "prompt-dt", "mh-prompt-dt"),
        n_task_heads=n_tasks if args.policy.startswith("mh-") else 1,
    )  # fmt: skip
    # every other PolicyConfig field from the Args field of the same name (sizes, prompt_layernorm, init, ...)
    by_name = {f.name: getattr(args, f.name) for f in fields(PolicyConfig) if f.name not in derived}
    return SeqPolicy(PolicyConfig(**derived, **by_name))


def policy_step(model, opt, sched, sampler, args, gen, amp):
    """One step of Algorithm 2: a batch per task with its prompts; focal loss (or MSE) at the state tokens."""
    hist, prompt, target, mask, task = sampler.sample(args.batch_per_task, gen)
    with amp:
        pred = model(hist, prompt, task)  # [B, K, out]
        gamma = args.focal_gamma if args.policy_loss == "focal" else 0.0  # gamma 0: cross-entropy
        loss = (policy_loss(model, pred, target, gamma) * mask).sum() / mask.sum()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
    opt.step()
    sched.step()
    return loss.detach(), pred.detach(), target, mask


def train_steps(
    model, opt, sched, sampler, args, gen, amp, n_steps: int, start: int = 0, writer=None, desc="policy",
    log_prefix: str = "", total: int | None = None, step_fn=None,
):  # fmt: skip
    """The policy's training loop (Algorithm 2); also driven by finetune_ml45.py. Returns the losses as one
    tensor (kept on the device: no host sync per step; `.item()` only at log time). `total`: the run's last
    iteration, so the progress line counts the whole run, not this stretch between two saves. `step_fn`: a
    baseline's own step, `policy_step`'s arguments plus `step` (the iteration), in its place."""
    model.train()
    losses, t0 = [], time.time()
    bar = progress(range(start, start + n_steps), total=total or start + n_steps, desc=desc, initial=start)
    for step in bar:
        if step_fn is None:
            loss, pred, target, mask = policy_step(
                model=model, opt=opt, sched=sched, sampler=sampler, args=args, gen=gen, amp=amp
            )
        else:
            loss, pred, target, mask = step_fn(
                model=model, opt=opt, sched=sched, sampler=sampler, args=args, gen=gen, amp=amp, step=step
            )
        losses.append(loss)
        if writer is not None and (step % args.log_every == 0 or step == start + n_steps - 1):
            check_finite(loss, f"{desc} ({'focal loss' if model.output == 'skill_index' else 'MSE'})", step)
            sps = (step + 1 - start) / (time.time() - t0)
            writer.add_scalar(f"{log_prefix}losses/policy_loss", loss.item(), step)
            if model.output == "skill_index":
                acc = ((pred.argmax(-1) == target) & mask).sum() / mask.sum()
                writer.add_scalar(f"{log_prefix}charts/skill_accuracy", acc.item(), step)
            writer.add_scalar(f"{log_prefix}charts/iters_per_second", sps, step)
            bar.set_postfix(loss=f"{loss.item():.4f}", it_s=f"{sps:.1f}")
    losses = torch.stack(losses).float().cpu() if losses else torch.zeros(0)
    check_finite(losses, desc, start + n_steps - 1)  # before the caller saves a checkpoint
    return losses


def build_training(args: Args, run: PolicyData, tasks: list[str], device) -> tuple[dict, SequenceSampler, nn.Module]:
    """The prompts, the batch sampler and the policy of a run (printed with their sizes)."""
    first = run.seqs[tasks[0]]
    token_table = token_table_of(run.skill_model)
    prompts = make_prompts(run.seqs, args.prompt_len, args.prompt_top_episodes, token_table)
    sampler = SequenceSampler(
        seqs=run.seqs, prompts=prompts, K=args.context_len, augment=args.augment, device=device,
        token_table=token_table, past_end=args.windows_past_end or args.policy != "go-skill",
    )  # fmt: skip
    max_timestep = (first["rtg"].shape[1] - 1) // first["stride"] + 1  # decisions per episode
    model = build_policy(args, run.skill_model, first["states"].shape[-1], max_timestep, len(tasks)).to(device)
    print(
        f"policy {args.policy}: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters, "
        f"{len(tasks)} tasks, {max_timestep} decisions per episode, phase offsets {sampler.n_offsets}"
    )
    if model.output == "skill_index":
        counts = torch.bincount(sampler.targets.flatten(), minlength=run.skill_model.M)
        print(f"skill labels at decision points: {counts.tolist()}")
    return prompts, sampler, model


def train_loop(
    args, model, opt, sched, sampler, gen, amp, start: int, writer, save, name="policy", hook=None, hook_every=0,
    step_fn=None,
) -> None:  # fmt: skip
    """Algorithm 2 from iteration `start` to --iters; `save(step)` every --save-every and --snapshot-every and at
    the end; `hook(step)` every `hook_every` iterations, before that step's save (HarmoDT's mask update);
    `step_fn`: train_steps'."""
    if (hook is None) != (hook_every == 0):
        raise ValueError(f"train_loop: hook and hook_every go together (hook {hook}, hook_every {hook_every})")
    t0, step = time.time(), start
    while step < args.iters:
        every = [e for e in (args.save_every, args.snapshot_every, hook_every) if e]
        n = min(args.iters, *(step + e - step % e for e in every)) - step
        losses = train_steps(
            model=model, opt=opt, sched=sched, sampler=sampler, args=args, gen=gen, amp=amp, n_steps=n, start=step,
            writer=writer, total=args.iters, step_fn=step_fn,
        )  # fmt: skip
        step += n
        if hook_every and step % hook_every == 0:
            hook(step)
        if save_due(step, args):
            save(step)
            print(f"iteration {step}: loss {losses[-100:].mean().item():.4f}")
    print_rate(name, args.iters - start, t0)


def main(args: Args) -> None:
    check_policy_args(args)
    tasks = resolve_tasks(args.tasks)
    last, device, amp, gen = start_policy_run(args)
    run = prepare(args, tasks, device, args.skill_checkpoint)
    prompts, sampler, model = build_training(args, run, tasks, device)
    opt, sched = make_optimizer(model, args)
    start = 0
    if args.resume:
        start = resume_policy(
            last=last, model=model, opt=opt, sched=sched, gen=gen, args=args, tasks=tasks, skill_ck=run.skill_ck
        )
    writer = make_writer(args, f"{args.exp_name}__{args.seed}__{int(time.time())}")
    ckpt = lambda step: policy_checkpoint(
        model=model, opt=opt, sched=sched, args=args, tasks=tasks, prompts=prompts,
        target_returns=prompts["target_return"], mean=run.mean, std=run.std, horizon=run.horizon,
        skill_ck=run.skill_ck, benchmark_seed=run.benchmark_seed, step=step,
        extra={"generator": gen.get_state(), "torch_rng": torch.get_rng_state()},
    )  # fmt: skip
    save = checkpoint_saver(ckpt, last, args)
    train_loop(args, model, opt, sched, sampler, gen=gen, amp=amp, start=start, writer=writer, save=save)
    save_atomic(ckpt(max(start, args.iters)), os.path.join(args.output_dir, "policy.pt"))
    print(f"wrote {os.path.join(args.output_dir, 'policy.pt')}")
    report_peak_memory(device)
    writer.close()


if __name__ == "__main__":
    cli(main, Args)
