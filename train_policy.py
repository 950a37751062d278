"""Stage 3 of GO-Skill: the skill-based high-level policy (and the flat DT baselines).

Reads:  `<data-dir>/<task>.npz` (collect_sac.py's loader) and, for GO-Skill, the skill checkpoint
        written right after extraction (`checkpoints/skills_extract.pt`: its goal encoder and
        codebook are frozen from then on, so this stage may run while enhancement continues).
Writes: `<output-dir>/policy.pt` (and `policy_last.pt` for --resume), TensorBoard logs in `runs/`.

Paper: Sec. 3.2, Algorithm 2, Figure 3 (GO-Skill); Sec. 2, Eq. 1-2 (Prompt-DT baseline).

    every trajectory cut at decision points T = 0, H, 2H, ...; each labelled with the skill of
    s_{T:T+H} by the frozen encoder + codebook (extract_skills.label_skills)
    tokens  [prompt (r*, s*, z*) x K*,  (r_T, s_T, z_T) x K]          (Prompt-DT layout)
    at each state token s_T: logits over the M skills for z'_T       (Eq. 8)
    loss    focal loss  -(1 - p)^gamma log p                           (Eq. 9)

`--policy prompt-dt` and `--policy mtdt` are the flat baselines of the paper on the same data and
code path: the same transformer over (return-to-go, state, action) per env step, action MSE
(Eq. 2); MTDT without the prompt.

Run:  python train_policy.py --tasks mt10                       (paper defaults, a GPU job)
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from collect_sac import ACT_DIM, EPISODE_LEN, GoSkillError, load_datasets, resolve_tasks
from extract_skills import (CKPT_VERSION, CausalTransformer, CheckpointError, label_skills, load_checkpoint,
                            load_skill_model, make_optimizer, pooled_stats, save_atomic, setup)


@dataclass
class Args:
    exp_name: str = "train_policy"
    """the name of this experiment (TensorBoard run name prefix)"""
    seed: int = 1
    """seed of initialisation and batch sampling"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA (with bf16 autocast) when available"""
    track: bool = False
    """log to Weights & Biases as well as TensorBoard"""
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

    policy: Literal["go-skill", "prompt-dt", "mtdt"] = "go-skill"
    """go-skill: skill-based policy; prompt-dt / mtdt: the flat baselines (action MSE per env step)"""
    n_layers: int = 6
    """transformer layers (Table 4)"""
    n_heads: int = 8
    """attention heads"""
    d_model: int = 256
    """transformer width"""
    dropout: float = 0.1
    """dropout"""
    context_len: int = 20
    """K: decision points (GO-Skill) or env steps (DT baselines) of history"""
    prompt_len: int = 10
    """K*: prompt length in the same units"""
    prompt_top_episodes: int = 5
    """training prompts are drawn from the task's this many best-return episodes; evaluation uses the best"""
    return_scale: float = 1000.0
    """return-to-go is divided by this"""
    focal_gamma: float = 2.0
    """focusing parameter gamma of Eq. 9; 0 = plain cross-entropy (Table 2)"""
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


# ----------------------------------------------------------------------------------------------
# Data: trajectories as (return-to-go, state, token) sequences
# ----------------------------------------------------------------------------------------------
def returns_to_go(rewards: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Undiscounted sum of rewards from each start to the episode's end: [E, 500], [L] -> [E, L]."""
    tail = np.cumsum(rewards[:, ::-1], axis=1, dtype=np.float64)[:, ::-1]  # tail[:, t] = sum_{t' >= t} r_t'
    return tail[:, starts].astype(np.float32)


def build_sequences(kind: str, data: dict, skill_model, obs_mean: torch.Tensor, obs_std: torch.Tensor,
                    return_scale: float, horizon: int) -> dict:
    """One task's episodes -> the policy's training sequences.

    GO-Skill (Sec. 3.2 "Dataset Preprocessing"): decision points T = 0, H, ..., every window
    s_{T:T+H} labelled by the frozen encoder + codebook: token = skill embedding, target = index
    (or the embedding itself for a continuous-skill checkpoint). DT baselines: every env step,
    token = target = action. Returns rtg [E, L] (scaled), states [E, L, S] (normalised),
    tokens [E, L, X], targets [E, L] or [E, L, X], timesteps [L], episode returns [E].
    """
    obs = torch.as_tensor(data["observations"])
    if kind == "go-skill":
        starts = np.arange(0, EPISODE_LEN - horizon + 1, horizon)
        idx, emb = label_skills(skill_model, obs, torch.as_tensor(data["actions"]), torch.as_tensor(starts))
        tokens, targets = emb, (idx if skill_model.use_vq else emb)
        timesteps = torch.as_tensor(starts // horizon)
    else:
        starts = np.arange(EPISODE_LEN)
        tokens = targets = torch.as_tensor(data["actions"])
        timesteps = torch.as_tensor(starts)
    return {"rtg": torch.as_tensor(returns_to_go(data["rewards"], starts)) / return_scale,
            "states": (obs[:, starts] - obs_mean) / obs_std, "tokens": tokens.float(), "targets": targets,
            "timesteps": timesteps.long(), "returns": torch.as_tensor(data["rewards"].sum(1))}


def make_prompts(seqs: dict[str, dict], prompt_len: int, top: int) -> dict:
    """Per task: its `top` best-return episodes as prompt sources (Prompt-DT); index 0 is the best.

    Returns tensors stacked over tasks: rtg [N, top, L], states [N, top, L, S], tokens [N, top, L, X],
    and target_return [N] (the best episode's return: the default target return at evaluation).
    """
    out = {k: [] for k in ("rtg", "states", "tokens", "target_return")}
    for t, s in seqs.items():
        best = torch.argsort(s["returns"], descending=True)[:top]
        best = torch.cat([best, best[:1].repeat(top - len(best))])  # fewer episodes than `top`
        for k in ("rtg", "states", "tokens"):
            out[k].append(s[k][best])
        out["target_return"].append(s["returns"][best[0]])
    return {k: torch.stack(v) for k, v in out.items()}


def eval_prompt(prompts: dict, prompt_len: int, timesteps: torch.Tensor) -> dict:
    """The evaluation prompt of every task: the first K* steps of its best episode (stored in the checkpoint)."""
    return {"rtg": prompts["rtg"][:, 0, :prompt_len].clone(), "states": prompts["states"][:, 0, :prompt_len].clone(),
            "tokens": prompts["tokens"][:, 0, :prompt_len].clone(),
            "timesteps": timesteps[:prompt_len].repeat(prompts["rtg"].shape[0], 1).clone()}


# ----------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------
class SeqPolicy(nn.Module):
    """Prompt-DT-style causal transformer over [prompt (r*, s*, x*) x K*, (r, s, x) x K] (Eq. 1, 8).

    x is the skill embedding (GO-Skill) or the action (DT). The output at each history state token
    is: skill logits [M] (GO-Skill), a skill embedding [D] (continuous-skill ablation) or an action [A].
    """

    def __init__(self, obs_dim: int, token_dim: int, out_dim: int, max_timestep: int, n_layers: int, n_heads: int,
                 d_model: int, dropout: float, context_len: int, prompt_len: int, use_prompt: bool, output: str):
        super().__init__()
        self.cfg = dict(obs_dim=obs_dim, token_dim=token_dim, out_dim=out_dim, max_timestep=max_timestep,
                        n_layers=n_layers, n_heads=n_heads, d_model=d_model, dropout=dropout, context_len=context_len,
                        prompt_len=prompt_len, use_prompt=use_prompt, output=output)
        self.use_prompt, self.output, self.K = use_prompt, output, context_len
        self.embed_rtg, self.embed_state = nn.Linear(1, d_model), nn.Linear(obs_dim, d_model)
        self.embed_token, self.embed_time = nn.Linear(token_dim, d_model), nn.Embedding(max_timestep, d_model)
        self.embed_ln = nn.LayerNorm(d_model)
        self.transformer = CausalTransformer(n_layers, n_heads, d_model, dropout, 3 * (context_len + prompt_len * use_prompt))
        self.head = nn.Linear(d_model, out_dim)

    def embed(self, rtg, states, tokens, timesteps):
        """[B, L], [B, L, S], [B, L, X], [B, L] -> interleaved [B, 3L, d] as (r_1, s_1, x_1, r_2, ...)."""
        tt = self.embed_time(timesteps)
        seq = torch.stack([self.embed_rtg(rtg[..., None]) + tt, self.embed_state(states) + tt,
                           self.embed_token(tokens) + tt], 2)  # [B, L, 3, d]
        return seq.flatten(1, 2)

    def forward(self, hist: tuple, prompt: Optional[tuple] = None) -> torch.Tensor:
        """hist / prompt = (rtg, states, tokens, timesteps); -> prediction at every history state token [B, L, out]."""
        x = self.embed(*hist)
        n_prompt = 0
        if self.use_prompt:
            p = self.embed(*prompt)
            n_prompt = p.shape[1]
            x = torch.cat([p, x], 1)
        h = self.transformer(self.embed_ln(x))
        out = self.head(h[:, n_prompt + 1:: 3])  # the state tokens of the history
        return torch.tanh(out) if self.output == "action" else out


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 9: FL = -(1 - p_t)^gamma log p_t, per element; gamma = 0 is cross-entropy."""
    logp = F.log_softmax(logits.float(), -1).gather(-1, target[..., None]).squeeze(-1)
    return -((1 - logp.exp()) ** gamma) * logp


def policy_loss(model: SeqPolicy, pred: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Per-position loss [B, L]: focal loss on skill indices, or squared L2 on embeddings / actions (Eq. 2)."""
    if model.output == "skill_index":
        return focal_loss(pred, target, gamma)
    return (pred.float() - target).pow(2).sum(-1)


class SequenceSampler:
    """All tasks' sequences on one device; windows of K with their prompts, by vectorised indexing."""

    def __init__(self, seqs: dict[str, dict], prompts: dict, K: int, K_star: int, device):
        cat = lambda k: torch.cat([s[k] for s in seqs.values()]).to(device)
        self.rtg, self.states, self.tokens, self.targets = cat("rtg"), cat("states"), cat("tokens"), cat("targets")
        self.timesteps = next(iter(seqs.values()))["timesteps"].to(device)
        counts = torch.tensor([len(s["rtg"]) for s in seqs.values()])
        self.ep_offset, self.ep_count = (torch.cumsum(counts, 0) - counts).to(device), counts.to(device)
        self.prompts = {k: v.to(device) for k, v in prompts.items()}
        self.n_tasks, self.K, self.K_star, self.L, self.device = len(seqs), K, K_star, self.rtg.shape[1], device

    def sample(self, per_task: int, gen: torch.Generator):
        dev, K, L = self.device, self.K, self.L
        task = torch.arange(self.n_tasks, device=dev).repeat_interleave(per_task)
        B = len(task)
        ep = self.ep_offset[task] + (torch.rand(B, generator=gen, device=dev) * self.ep_count[task]).long()
        # window start in [-(K-1), L-1], clipped to the episode: covers short histories at the start
        si = torch.randint(-(K - 1), L, (B,), generator=gen, device=dev)
        start, length = si.clamp_min(0), (si + K).clamp_max(L) - si.clamp_min(0)
        ar = torch.arange(K, device=dev)
        j = (start[:, None] + ar).clamp_max(L - 1)  # [B, K]; positions >= length are padding (masked)
        mask = ar[None] < length[:, None]
        hist = (self.rtg[ep[:, None], j], self.states[ep[:, None], j], self.tokens[ep[:, None], j], self.timesteps[j])
        # prompt: a random segment of K* steps of one of the task's best episodes
        pe = torch.randint(0, self.prompts["rtg"].shape[1], (B,), generator=gen, device=dev)
        ps = torch.randint(0, L - self.K_star + 1, (B,), generator=gen, device=dev)[:, None] + torch.arange(self.K_star, device=dev)
        prompt = (self.prompts["rtg"][task[:, None], pe[:, None], ps], self.prompts["states"][task[:, None], pe[:, None], ps],
                  self.prompts["tokens"][task[:, None], pe[:, None], ps], self.timesteps[ps])
        return hist, prompt, self.targets[ep[:, None], j], mask


# ----------------------------------------------------------------------------------------------
# Checkpoint helpers used by evaluate.py and finetune_ml45.py
# ----------------------------------------------------------------------------------------------
def load_policy(path: str, device="cpu") -> tuple[SeqPolicy, dict]:
    ck = load_checkpoint(path, "policy", device)
    model = SeqPolicy(**ck["model_args"]).to(device)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck


def prepare(args, tasks: list[str], device, skill_ck_path: Optional[str]):
    """Data, frozen skill model and sequences for a policy run (shared with finetune_ml45.py)."""
    data = load_datasets(args.data_dir, tasks, args.data_quality)
    skill_model, skill_ck = None, None
    if args.policy == "go-skill":
        skill_model, skill_ck = load_skill_model(skill_ck_path, device)
        obs_dim = data[tasks[0]]["observations"].shape[-1]
        if skill_ck["model_args"]["obs_dim"] != obs_dim:
            raise CheckpointError(f"{skill_ck_path}: field 'model_args.obs_dim': expected {obs_dim} (the data), "
                                  f"found {skill_ck['model_args']['obs_dim']}")
        mean, std = skill_model.obs_mean.cpu(), skill_model.obs_std.cpu()
    else:
        mean, std, _ = pooled_stats(data)
    horizon = skill_model.H if skill_model is not None else 1
    seqs = {t: build_sequences(args.policy, data[t], skill_model, mean, std, args.return_scale, horizon) for t in tasks}
    return data, skill_model, skill_ck, seqs, mean, std, horizon


def build_policy(args, skill_model, obs_dim: int, max_timestep: int) -> SeqPolicy:
    if args.policy == "go-skill":
        token_dim = skill_model.cfg["skill_dim"]
        output = "skill_index" if skill_model.use_vq else "skill_embedding"
        out_dim = skill_model.M if skill_model.use_vq else token_dim
    else:
        token_dim, out_dim, output = ACT_DIM, ACT_DIM, "action"
    return SeqPolicy(obs_dim, token_dim, out_dim, max_timestep, args.n_layers, args.n_heads, args.d_model, args.dropout,
                     args.context_len, args.prompt_len, args.policy != "mtdt", output)


def policy_step(model, opt, sched, sampler, args, gen, amp):
    """One step of Algorithm 2: a batch per task with its prompts; focal loss (or MSE) at the state tokens."""
    hist, prompt, target, mask = sampler.sample(args.batch_per_task, gen)
    with amp:
        pred = model(hist, prompt)  # [B, K, out]
        loss = (policy_loss(model, pred, target, args.focal_gamma) * mask).sum() / mask.sum()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
    opt.step()
    sched.step()
    return loss.detach(), pred.detach(), target, mask


def train_steps(model, opt, sched, sampler, args, gen, amp, n_steps: int, start: int = 0, writer=None, desc="policy",
                log_prefix: str = ""):
    """The policy's training loop (Algorithm 2); also driven by finetune_ml45.py. Returns the last losses."""
    from tqdm import tqdm

    model.train()
    losses, t0 = [], time.time()
    bar = tqdm(range(start, start + n_steps), desc=desc, disable=not sys.stderr.isatty())
    for step in bar:
        loss, pred, target, mask = policy_step(model, opt, sched, sampler, args, gen, amp)
        losses.append(loss.item())
        if writer is not None and (step % args.log_every == 0 or step == start + n_steps - 1):
            sps = (step + 1 - start) / (time.time() - t0)
            writer.add_scalar(f"{log_prefix}losses/policy_loss", loss.item(), step)
            if model.output == "skill_index":
                acc = ((pred.argmax(-1) == target) & mask).sum() / mask.sum()
                writer.add_scalar(f"{log_prefix}charts/skill_accuracy", acc.item(), step)
            writer.add_scalar(f"{log_prefix}charts/iters_per_second", sps, step)
            bar.set_postfix(loss=f"{loss.item():.4f}", it_s=f"{sps:.1f}")
    return losses


def policy_checkpoint(model, opt, sched, args, tasks, prompts_eval, target_returns, mean, std, horizon, skill_ck,
                      benchmark_seed, step, extra=None) -> dict:
    return {"format_version": CKPT_VERSION, "kind": "policy", "policy": args.policy, "model_args": model.cfg,
            "model": model.state_dict(), "tasks": tasks, "prompts": prompts_eval,
            "target_returns": {t: float(r) for t, r in zip(tasks, target_returns)}, "return_scale": args.return_scale,
            "obs_mean": mean, "obs_std": std, "horizon": horizon, "benchmark_seed": benchmark_seed,
            "skill_set_id": skill_ck["skill_set_id"] if skill_ck else None, "data_quality": args.data_quality,
            "args": asdict(args), "step": step, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            **(extra or {})}


def main(args: Args) -> None:
    from torch.utils.tensorboard import SummaryWriter

    tasks = resolve_tasks(args.tasks)
    device, amp, gen = setup(args)
    data, skill_model, skill_ck, seqs, mean, std, horizon = prepare(args, tasks, device, args.skill_checkpoint)
    benchmark_seed = data[tasks[0]]["metadata"]["benchmark_seed"]
    if skill_ck is not None and skill_ck["benchmark_seed"] != benchmark_seed:
        raise CheckpointError(f"{args.skill_checkpoint}: field 'benchmark_seed': expected {benchmark_seed} "
                              f"(the data), found {skill_ck['benchmark_seed']}")
    first = seqs[tasks[0]]
    prompts = make_prompts(seqs, args.prompt_len, args.prompt_top_episodes)
    sampler = SequenceSampler(seqs, prompts, args.context_len, args.prompt_len, device)
    model = build_policy(args, skill_model, first["states"].shape[-1], int(first["timesteps"].max()) + 1).to(device)
    opt, sched = make_optimizer(model, args)
    print(f"policy {args.policy}: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters, "
          f"{len(tasks)} tasks, sequences of {sampler.L} steps, device {device}")
    if model.output == "skill_index":
        counts = torch.bincount(sampler.targets.flatten(), minlength=skill_model.M)
        print(f"skill labels at decision points: {counts.tolist()}")

    last = os.path.join(args.output_dir, "policy_last.pt")
    start = 0
    if args.resume and os.path.exists(last):
        ck = load_checkpoint(last, "policy", device)
        if ck["model_args"] != model.cfg or ck["tasks"] != tasks or ck["policy"] != args.policy:
            raise CheckpointError(f"{last}: field 'model_args': differs from this run's args (policy, sizes or tasks)")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["generator"])
        start = int(ck["step"])
        print(f"resumed from {last} at iteration {start}")

    writer = SummaryWriter(os.path.join("runs", f"{args.exp_name}__{args.seed}__{int(time.time())}"))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    prompts_eval = eval_prompt(prompts, args.prompt_len, first["timesteps"])
    ckpt = lambda step: policy_checkpoint(model, opt, sched, args, tasks, prompts_eval, prompts["target_return"], mean, std,
                                          horizon, skill_ck, benchmark_seed, step, {"generator": gen.get_state()})
    t0, step = time.time(), start
    while step < args.iters:
        n = min(args.save_every - step % args.save_every, args.iters - step)
        losses = train_steps(model, opt, sched, sampler, args, gen, amp, n, step, writer)
        step += n
        save_atomic(ckpt(step), last)
        print(f"iteration {step}: loss {np.mean(losses[-100:]):.4f}")
    el = time.time() - t0
    print(f"policy: {args.iters - start} iterations in {el:.0f}s ({el / max(1, args.iters - start):.3f} s/iteration)")
    os.makedirs(args.output_dir, exist_ok=True)
    save_atomic(ckpt(step), os.path.join(args.output_dir, "policy.pt"))
    print(f"wrote {os.path.join(args.output_dir, 'policy.pt')}")
    writer.close()


if __name__ == "__main__":
    import tyro

    try:
        main(tyro.cli(Args))
    except GoSkillError as e:
        sys.exit(f"error: {e}")
