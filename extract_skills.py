"""Stage 2 of GO-Skill: goal-oriented skill extraction and skill enhancement.

Reads:  `<data-dir>/<task>.npz` through goskill_utils.py's loader.
Writes: `<output-dir>/skills_extract.pt`  frozen goal encoder + codebook after extraction
                                          (all that train_policy.py needs; it may start then),
        `<output-dir>/skills.pt`          the final skill model after enhancement,
        `<output-dir>/skills_last.pt`     periodic state for --resume,
        `<output-dir>/skill_distribution.{json,png}`, `<output-dir>/skill_stats.json`,
        TensorBoard logs in `runs/`.

Paper: Sec. 3.1, Algorithm 1, Figure 2.

    extraction (--extract-iters)                      enhancement (--enhance-iters)
    windows s_{t:t+H}, a_{t:t+H-1}, equal per task     every window labelled with its skill,
      G(s_{t+h} - s_t) = z_{t,h}        (Eq. 4, 6)       batches uniform over skill classes
      z_{t,H} -> nearest code  = skill  (Eq. 5)        G and codebook frozen
      decoder(skill, z_{t,<H}, s, a) -> a  (Eq. 7)     decoder alone, action MSE
      loss = action MSE + L_VQ          (Eq. 3)

Imports no stage. Shared modules: the causal transformer of the decoder (the policy's backbone too):
goskill_nn.py; checkpoints, resume and argument checks: goskill_run.py; tables and heatmaps: goskill_report.py;
task names: goskill_env.py.

Run:  python extract_skills.py --tasks mt10 --data-dir data          (paper defaults, a GPU job)
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, fields
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from goskill_env import resolve_tasks
from goskill_nn import CausalTransformer
from goskill_report import extraction_stats, per_skill_mse, skill_distribution_outputs, skill_eval_sets
from goskill_run import check_skill_args, finish_skill_run, skill_output_paths, start_skill_run
from goskill_utils import (
    ACT_DIM,
    EPISODE_LEN,
    OBS_DIM,
    EpisodeData,
    build_from_checkpoint,
    check_finite,
    cli,
    ensure_writable,
    load_checkpoint,
    make_writer,
    print_rate,
    progress,
    report_peak_memory,
    save_atomic,
    setup,
)


# ----------------------------------------------------------------------------------------------
# Model: its sizes and switches, the goal encoder G, the codebook, the skill model (Figure 2)
# ----------------------------------------------------------------------------------------------
@dataclass
class SkillModelConfig:
    """The skill model's sizes and switches (nanoGPT's GPTConfig), and the one place of their defaults: `Args`
    takes its model flags' defaults from here and `model_config` copies them back by name. A checkpoint stores
    `asdict(cfg)` as `model_args`. A new model flag = a field here (default: the behaviour before it) and an
    `Args` field of the same name; changing a default here changes new runs only if they are re-trained: bump
    goskill_utils.CKPT_VERSION when an existing checkpoint would load into another layout."""

    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM
    horizon: int = 10
    n_skills: int = 16
    skill_dim: int = 64
    n_layers: int = 6
    n_heads: int = 8
    d_model: int = 256
    dropout: float = 0.1
    encoder_hidden: int = 256
    no_reached_goal: bool = False
    continuous_skills: bool = False
    action_encoder: bool = False
    multi_head: bool = False
    codebook: str = "ema"
    ema_decay: float = 0.8
    decoder_embedding: str = "shared"
    decoder_input_ln: bool = True
    decoder_positions: str = "token"
    positions_before_ln: bool = False
    init: str = "gpt2"


def mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    """The official goal encoder's layout: Linear, LayerNorm, [Linear, ReLU] x 2, Linear, Tanh."""
    return nn.Sequential(
        nn.Linear(inp, hidden),
        nn.LayerNorm(hidden),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, out),
        nn.Tanh(),
    )


class VectorQuantizer(nn.Module):
    """Codebook of M skill embeddings; nearest code by L2 with a straight-through gradient.

    kind "grad": Eq. 3 as the paper writes it, the codes trained by gradient. kind "ema" (official: the
    vendored vector-quantize-pytorch, decay 0.8, commitment weight 1): each code is the moving average of the
    goals assigned to it, count_j <- d count_j + (1-d) n_j, sum_j <- d sum_j + (1-d) sum_{i->j} z_i,
    e_j = sum_j / count_j (Laplace-smoothed counts), updated in training mode only while `update_ema` is on
    (freeze_encoder_and_codebook turns it off); the loss is the commitment term alone.

    The quantiser's interface (what the rest of the code calls; another quantiser, e.g. FSQ, implements it as an
    nn.Module built by SkillModel as `VectorQuantizer(n_codes, dim, kind, decay)`; its parameters are frozen in
    enhancement):
        codebook                       [M, D] the skill embeddings (the policy's tokens, deployment's skills)
        nearest(z) -> idx              Eq. 5: z [..., D] -> code indices [...] (labelling, deployment)
        forward(z, alpha)              -> (z_q [B, D] with a straight-through gradient, idx [B], loss scalar)
        commitment_weight(vq_alpha)    the alpha passed to forward (vq_alpha: --vq-alpha, None for the default)
        action_loss_scale(act_dim)     the factor on the action MSE in extraction, enhancement and fine-tuning
        init_codes(z, batch, gen)      at --kmeans-init-step: the codes from goal embeddings z [N, D]
                                       (`batch`: windows per extraction batch)
        after_step(step, idx, z, gen, args) -> int
                                       after each quantised extraction step: bookkeeping on the batch's codes idx
                                       and goals z; returns how many codes it re-seeded (logged)
        update_ema                     an attribute enhancement sets to False (the codebook frozen)
    run_extraction, extraction_loss and enhancement_step call these and nothing else.
    """

    def __init__(self, n_codes: int, dim: int, kind: str = "grad", decay: float = 0.8):
        super().__init__()
        self.kind, self.decay, self.update_ema = kind, decay, True
        self.codebook = nn.Parameter(torch.randn(n_codes, dim) * 0.1, requires_grad=kind == "grad")
        if kind == "ema":
            self.register_buffer("ema_count", torch.ones(n_codes))
            self.register_buffer("ema_sum", self.codebook.detach().clone())
        # code counts since the last re-seed (extraction only; not saved: a resumed run starts them afresh)
        self.register_buffer("usage", torch.zeros(n_codes), persistent=False)

    def commitment_weight(self, vq_alpha: float | None) -> float:
        """alpha of Eq. 3: --vq-alpha, else 1.0 for the EMA codebook (official) and 0.25 for grad (VQ-VAE)."""
        if vq_alpha is not None:
            return vq_alpha
        return 1.0 if self.kind == "ema" else 0.25

    def action_loss_scale(self, act_dim: int) -> float:
        """The factor on the batch's L_MSE: with the EMA codebook 1 / A (official: the action loss a mean over
        action dims, like the commitment term), else 1."""
        return 1.0 / act_dim if self.kind == "ema" else 1.0

    @torch.no_grad()
    def init_codes(self, z: torch.Tensor, batch: int, gen: torch.Generator) -> None:
        """The codebook <- k-means of goal embeddings z [N, D]; EMA counts: each code's share of a batch."""
        centres = kmeans(z, len(self.codebook), 20, gen)
        share = torch.bincount(torch.cdist(z, centres).argmin(1), minlength=len(self.codebook)) / len(z)
        self.set_codes(centres, share * batch)  # EMA counts: goals per batch
        self.usage.zero_()

    @staticmethod
    def reseed_due(step: int, args) -> bool:
        """Re-seed dead codes at this extraction step? Every --reseed-every steps after the k-means
        initialisation, but never in the last --reseed-every steps: a code put in then would be saved without
        the encoder and decoder ever having trained against it."""
        since = step + 1 - args.kmeans_init_step
        return (
            args.reseed_every > 0
            and since > 0
            and since % args.reseed_every == 0
            and step + args.reseed_every < args.extract_iters
        )

    @torch.no_grad()
    def after_step(self, step: int, idx: torch.Tensor, z: torch.Tensor, gen: torch.Generator, args) -> int:
        """Counts the batch's codes; when `reseed_due`, codes unused since the last re-seed are re-seeded with
        goal embeddings of the batch (--reseed-every; not in the paper or the official code). -> codes re-seeded."""
        self.usage.index_add_(0, idx, torch.ones_like(idx, dtype=self.usage.dtype))  # bincount would sync on CUDA
        if not self.reseed_due(step, args):
            return 0
        dead = (self.usage == 0).nonzero().flatten()
        if len(dead):  # re-seed dead codes with goal embeddings of the current batch
            pick = torch.randint(0, len(z), (len(dead),), generator=gen, device=z.device)
            self.set_codes(z.detach().float()[pick], torch.ones(len(dead), device=z.device), dead)
        self.usage.zero_()
        return len(dead)

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """Eq. 5: j = argmin_j ||z - e_j||_2, for z [..., D] -> [...]. In fp32 even inside autocast."""
        with torch.autocast(z.device.type, enabled=False):
            d = (
                z.float().pow(2).sum(-1, keepdim=True)
                - 2 * z.float() @ self.codebook.float().t()
                + self.codebook.float().pow(2).sum(-1)
            )
        return d.argmin(-1)

    @torch.no_grad()
    def set_codes(self, codes: torch.Tensor, counts: torch.Tensor, which: torch.Tensor | None = None) -> None:
        """Put `codes` [k, D] into the codebook (all codes, or those in `which`); for EMA also its moving
        averages, as if each code had been assigned `counts` [k] goals per batch."""
        which = torch.arange(len(self.codebook), device=codes.device) if which is None else which
        self.codebook[which] = codes.float()
        if self.kind == "ema":
            self.ema_count[which] = counts.float()
            self.ema_sum[which] = codes.float() * counts.float()[:, None]

    @torch.no_grad()
    def ema_step(self, z: torch.Tensor, idx: torch.Tensor, eps: float = 1e-5) -> None:
        """One EMA update from the batch's goals z [B, D] and their codes idx [B]. In fp32 even inside
        autocast (the official codebook is fp32): under bf16 the cluster sums onehot^T z would be bf16."""
        with torch.autocast(z.device.type, enabled=False):
            onehot = F.one_hot(idx, len(self.codebook)).float()  # [B, M]
            self.ema_count.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
            self.ema_sum.mul_(self.decay).add_(onehot.t() @ z.float(), alpha=1 - self.decay)
            n = self.ema_count.sum()
            smoothed = (self.ema_count + eps) / (n + len(self.codebook) * eps) * n  # Laplace smoothing (official)
            self.codebook.copy_(self.ema_sum / smoothed[:, None])

    def forward(self, z: torch.Tensor, alpha: float):
        idx = self.nearest(z)
        e = self.codebook[idx]
        if self.kind == "ema":
            # official: commitment alone, a mean over batch and dims; the codes move by EMA, not by gradient
            loss = alpha * (z - e.detach()).float().pow(2).mean()
            if self.training and self.update_ema:
                self.ema_step(z.detach(), idx)  # fp32 inside, whatever the autocast
        else:
            # Eq. 3: L_VQ = ||sg[z] - e||^2 + alpha ||z - sg[e]||^2 (squared L2 over dims, mean over batch)
            loss = (z.detach() - e).pow(2).sum(-1).mean() + alpha * (z - e.detach()).pow(2).sum(-1).mean()
        z_q = z + (e - z).detach()  # straight-through: forward value e, gradient flows to z
        return z_q, idx, loss


class SkillModel(nn.Module):
    """Goal encoder G, skill codebook F and skill decoder P (Figure 2)."""

    config_class = SkillModelConfig

    def __init__(self, cfg: SkillModelConfig):
        super().__init__()
        self.cfg = cfg
        obs_dim, act_dim, horizon, d_model = cfg.obs_dim, cfg.act_dim, cfg.horizon, cfg.d_model
        self.H, self.M, self.act_dim = horizon, cfg.n_skills, act_dim
        self.use_rg, self.use_vq, self.use_action_encoder, self.multi_head = (
            not cfg.no_reached_goal,
            not cfg.continuous_skills,
            cfg.action_encoder,
            cfg.multi_head,
        )
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("act_std", torch.ones(act_dim))  # for the AE encoder input only
        # G: state difference -> z (Eq. 4, 6). AE ablation: a second MLP encodes the actions.
        self.goal_encoder = mlp(obs_dim, cfg.encoder_hidden, cfg.skill_dim)
        self.action_encoder = mlp(horizon * act_dim, cfg.encoder_hidden, cfg.skill_dim) if cfg.action_encoder else None
        self.vq = VectorQuantizer(cfg.n_skills, cfg.skill_dim, cfg.codebook, cfg.ema_decay)
        # the skill and the reached goals are both points of the goal space: official, one embedding for both
        self.embed_skill = nn.Linear(cfg.skill_dim, d_model)
        self.embed_goal = nn.Linear(cfg.skill_dim, d_model) if cfg.decoder_embedding == "separate" else None
        self.embed_state, self.embed_action = nn.Linear(obs_dim, d_model), nn.Linear(act_dim, d_model)
        self.embed_step = nn.Embedding(horizon, d_model) if cfg.decoder_positions == "timestep" else None
        self.input_ln = nn.LayerNorm(d_model) if cfg.decoder_input_ln else None
        self.tokens_per_step = 3 if self.use_rg else 2
        n_tokens, token_positions = 1 + self.tokens_per_step * horizon, cfg.decoder_positions == "token"
        # per-token positions inside the transformer (after the input LayerNorm), or added to the tokens before it
        # (--positions-before-ln: where the authors add their step embedding)
        before = token_positions and cfg.positions_before_ln
        self.pos_before_ln = nn.Parameter(torch.zeros(1, n_tokens, d_model)) if before else None
        self.decoder = CausalTransformer(
            cfg.n_layers,
            cfg.n_heads,
            d_model,
            cfg.dropout,
            n_tokens,
            positions=token_positions and not before,
            init=cfg.init,
        )
        self.action_head = nn.Linear(d_model, act_dim * (cfg.n_skills if cfg.multi_head else 1))

    @torch.no_grad()
    def heads_from_first(self) -> None:
        """MH-GO-Skill at the codebook's k-means initialisation: every skill's action head <- head 0, the one the
        continuous-goal warm-up trained (its index is 0 before there are codes). Deviation: the authors' k-means at
        step 0 has no warm-up, so their heads all start at their initialisation."""
        w, b = self.action_head.weight.view(self.M, self.act_dim, -1), self.action_head.bias.view(self.M, self.act_dim)
        w[1:], b[1:] = w[0], b[0]

    @torch.no_grad()
    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor, act_std: torch.Tensor) -> None:
        self.obs_mean.copy_(mean), self.obs_std.copy_(std), self.act_std.copy_(act_std)

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def goals(self, obs_n: torch.Tensor) -> torch.Tensor:
        """z_{t,h} = G(s_{t+h} - s_t) for normalised windows [B, h+1, S] -> [B, h+1, D] (Eq. 6)."""
        return self.goal_encoder(obs_n - obs_n[:, :1])

    def skill_input(self, obs_n: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The vector that is quantised: the goal z_{t,H} (Eq. 4), or the actions in the AE ablation.

        Always fp32, outside any autocast: training, enhancement, labelling and deployment then pick the
        same code for the same window (under bf16 a window near a code boundary could flip).
        """
        with torch.autocast(obs_n.device.type, enabled=False):
            if self.use_action_encoder:
                return self.action_encoder((act.float() / self.act_std).flatten(1))  # [B, H*A] -> [B, D]
            return self.goal_encoder(obs_n[:, -1].float() - obs_n[:, 0].float())

    @property
    def codebook(self) -> torch.Tensor:
        """The M skill embeddings F [M, D] (Eq. 5): the policy's skill tokens are these rows."""
        return self.vq.codebook

    def skill_embedding(self, idx: torch.Tensor) -> torch.Tensor:
        """Skill indices -> their embeddings F(idx) in fp32, what the decoder is conditioned on at deployment."""
        return self.vq.codebook[idx].float()

    def quantize(self, z: torch.Tensor, alpha: float):
        """-> (skill embedding, skill index or -1, VQ loss)."""
        if not self.use_vq:  # Table 1 "VQ" ablation: the continuous embedding is the skill
            return z, torch.full(z.shape[:-1], -1, dtype=torch.long, device=z.device), z.new_zeros(())
        return self.vq(z, alpha)

    def decode(
        self,
        skill: torch.Tensor,
        reached: torch.Tensor,
        states: torch.Tensor,
        actions: torch.Tensor,
        skill_idx: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Eq. 7. skill [B, D]; reached [B, T, D]; states [B, T, S]; actions [B, T, A] (T <= H).

        Tokens [skill, (z_{t,0}, s_t, a_t), ..., (z_{t,T-1}, s_{t+T-1}, a_{t+T-1})]; the action a_{t+h}
        is read at the state token of step h, which sees a_{<h} only (causal). -> [B, T, A] in [-1, 1].
        """
        B, T, _ = states.shape
        per_step = [self.embed_state(states), self.embed_action(actions)]
        if self.use_rg:
            per_step.insert(0, (self.embed_skill if self.embed_goal is None else self.embed_goal)(reached))
        if self.embed_step is not None:  # official: the window step h on each of the step's tokens
            per_step = [e + self.embed_step.weight[:T] for e in per_step]
        steps = torch.stack(per_step, 2).reshape(B, T * self.tokens_per_step, -1)  # [B, T*k, d]
        tokens = torch.cat([self.embed_skill(skill)[:, None], steps], 1)  # [B, 1+T*k, d]
        if self.pos_before_ln is not None:
            tokens = tokens + self.pos_before_ln[:, : tokens.shape[1]]
        x = self.decoder(tokens if self.input_ln is None else self.input_ln(tokens))  # [B, 1+T*k, d]
        state_pos = 1 + torch.arange(T, device=x.device) * self.tokens_per_step + (1 if self.use_rg else 0)
        out = self.action_head(x[:, state_pos])  # [B, T, A] or [B, T, M*A]
        if self.multi_head:  # MH-GO-Skill: the head of the window's skill
            out = out.view(B, T, self.M, self.act_dim)[torch.arange(B, device=x.device), :, skill_idx]
        return torch.tanh(out)

    def forward(self, obs_n: torch.Tensor, act: torch.Tensor, alpha: float, quantize: bool = True):
        """One window: obs_n [B, H+1, S] normalised, act [B, H, A] -> (pred [B, H, A], idx [B], vq loss, z [B, D])."""
        z = self.skill_input(obs_n, act)
        if quantize:
            skill, idx, vq_loss = self.quantize(z, alpha)
        else:  # before the k-means initialisation of the codebook: continuous goals
            skill, idx, vq_loss = z, torch.zeros(z.shape[0], dtype=torch.long, device=z.device), z.new_zeros(())
        reached = self.goals(obs_n[:, :-1]) if self.use_rg else None  # z_{t,0..H-1}, against s_t
        return self.decode(skill, reached, obs_n[:, :-1], act, idx), idx, vq_loss, z


def action_mse(pred: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Algorithm 1: L_MSE = 1/H sum_t' ||a~_t' - a_t'||^2, per window [B, H, A] -> [B]."""
    return (pred.float() - act).pow(2).sum(-1).mean(-1)


def action_loss_scale(model: SkillModel) -> float:
    """The factor on the batch's L_MSE in extraction, enhancement and fine-tuning alike: the quantiser's."""
    return model.vq.action_loss_scale(model.act_dim)


# ----------------------------------------------------------------------------------------------
# The run's flags (model flags default to SkillModelConfig's)
# ----------------------------------------------------------------------------------------------
@dataclass
class Args:
    exp_name: str = "extract_skills"
    """the name of this experiment (TensorBoard run name prefix)"""
    seed: int = 1
    """seed of initialisation and batch sampling"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when available"""
    bf16: bool = True
    """bf16 autocast of the training forward passes on CUDA and on CPUs with native bf16 (AMX / avx512_bf16);
    skill codes are always chosen in fp32. --no-bf16: fp32 throughout"""
    track: bool = False
    """mirror the TensorBoard logs to Weights & Biases (`pip install wandb`; project $WANDB_PROJECT or go-skill)"""
    output_dir: str = "checkpoints"
    """folder for the skill checkpoints, the skill distribution and statistics"""
    data_dir: str = "data"
    """folder with `<task>.npz` from collect_sac.py"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train, ml45-test) or a comma list of task names"""
    data_quality: Literal["near-optimal", "sub-optimal"] = "near-optimal"
    """near-optimal: all data; sub-optimal: the first 50 % of each task's transitions"""

    # skill model (paper Tables 4 and 5)
    horizon: int = SkillModelConfig.horizon
    """skill horizon H"""
    n_skills: int = SkillModelConfig.n_skills
    """codebook size M"""
    skill_dim: int = SkillModelConfig.skill_dim
    """goal / skill embedding size |Z|"""
    n_layers: int = SkillModelConfig.n_layers
    """decoder transformer layers"""
    n_heads: int = SkillModelConfig.n_heads
    """decoder attention heads"""
    d_model: int = SkillModelConfig.d_model
    """decoder width"""
    dropout: float = SkillModelConfig.dropout
    """dropout in the decoder"""
    encoder_hidden: int = SkillModelConfig.encoder_hidden
    """hidden width of the goal-encoder MLP"""
    codebook: Literal["ema", "grad"] = SkillModelConfig.codebook
    """ema: codes are moving averages of their goals (--ema-decay), a commitment loss alone (official;
    docs/implementation.md item 6); grad: Eq. 3 as written, codes trained by the gradient of ||sg[z] - e||^2"""
    ema_decay: float = SkillModelConfig.ema_decay
    """--codebook ema: decay of the moving averages (official: 0.8)"""
    vq_alpha: float | None = None
    """alpha of Eq. 3, the commitment weight. Default: 1.0 on a per-dimension mean for --codebook ema (official,
    with the action loss also a per-dimension mean); 0.25 on the squared L2 summed over dims for grad (VQ-VAE's)"""
    decoder_embedding: Literal["shared", "separate"] = SkillModelConfig.decoder_embedding
    """shared: one linear embedding for the skill and the reached goals z_{t,h}, which live in the same goal
    space (official; docs/implementation.md item 9); separate: one each"""
    decoder_input_ln: bool = SkillModelConfig.decoder_input_ln
    """LayerNorm over the decoder's input tokens (official; docs/implementation.md item 9)"""
    decoder_positions: Literal["timestep", "token"] = SkillModelConfig.decoder_positions
    """timestep: a learned embedding of the step h in the window added to the step's tokens, none on the skill
    token (official); token: a learned position embedding per token of the 1 + 3H"""
    positions_before_ln: bool = SkillModelConfig.positions_before_ln
    """--decoder-positions token: the per-token positions added to the tokens before the decoder's input LayerNorm
    (where the authors add their step embedding); default: inside the transformer, after it"""
    init: Literal["gpt2", "torch"] = SkillModelConfig.init
    """gpt2: transformer-block Linear weights N(0, 0.02), biases 0 (official, HF GPT-2); torch: PyTorch's default"""

    # optimisation
    lr: float = 3e-4
    """AdamW learning rate"""
    weight_decay: float = 1e-4
    """AdamW weight decay (official code)"""
    warmup_steps: int = 5000
    """linear learning-rate warm-up of extraction (official code)"""
    grad_clip: float = 1.0
    """gradient-norm clip"""
    batch_per_task: int = 16
    """windows per task in each batch (official skill model: 16; Table 4 says 8)"""
    extract_iters: int = 30_000
    """skill extraction iterations t_e"""
    enhance_iters: int = 70_000
    """skill enhancement iterations"""
    kmeans_init_step: int = 500
    """extraction steps with continuous goals before the codebook is set by k-means on them"""
    reseed_every: int = 0
    """re-seed codes unused over this many extraction steps with current goal embeddings, never in the last this
    many steps of extraction (every saved code was trained against); 0: never (official)"""
    log_every: int = 100
    """TensorBoard interval"""
    save_every: int = 5000
    """write `skills_last.pt` for --resume every this many iterations"""
    resume: bool = False
    """continue from `<output-dir>/skills_last.pt` (the model args must match)"""
    snapshot_every: int = 0
    """also write `skills_enhance_<k>.pt` every this many enhancement iterations k (scripts/learning_curve.py)"""

    # ablations (paper Table 1, Table 2, Sec. 5.2, Figure 6)
    no_reached_goal: bool = SkillModelConfig.no_reached_goal
    """Table 1 "RG": the decoder sees no reached-goal tokens z_{t,h<H}"""
    continuous_skills: bool = SkillModelConfig.continuous_skills
    """Table 1 "VQ": no codebook; the skill is the continuous goal embedding (policy regresses it)"""
    action_encoder: bool = SkillModelConfig.action_encoder
    """Table 1 "AE": skills encoded from the action sub-sequence a_{t:t+H-1} instead of the goal"""
    no_resampling: bool = False
    """Table 2: enhancement samples windows uniformly instead of uniformly per skill class"""
    enhance_optimizer: Literal["fresh", "continue"] = "fresh"
    """fresh: the enhancement trains the decoder with a new AdamW; continue: with the extraction's AdamW, its
    moments and step count (the authors' interleaved loop; its learning rate is constant after the warm-up, which
    ends inside extraction)"""
    multi_head: bool = SkillModelConfig.multi_head
    """MH-GO-Skill (Sec. 5.2): one action head per skill code in the decoder"""


# ----------------------------------------------------------------------------------------------
# Skill extraction (Algorithm 1, top)
# ----------------------------------------------------------------------------------------------
def kmeans(x: torch.Tensor, k: int, iters: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding + Lloyd iterations; x [N, D] -> centres [k, D]."""
    centres = x[torch.randint(len(x), (1,), generator=gen, device=x.device)]
    for _ in range(1, k):
        d = torch.cdist(x, centres).min(1).values.pow(2)
        centres = torch.cat([centres, x[torch.multinomial(d / d.sum() + 1e-12, 1, generator=gen)]])
    for _ in range(iters):
        assign = torch.cdist(x, centres).argmin(1)
        for j in range(k):
            if (assign == j).any():
                centres[j] = x[assign == j].mean(0)
    return centres


def extraction_loss(model: SkillModel, obs_w: torch.Tensor, act_w: torch.Tensor, alpha: float, quantize: bool):
    """Algorithm 1, top: the scaled action MSE + L_VQ of one batch of windows. -> (loss, mse, vq_loss, idx, z)."""
    pred, idx, vq_loss, z = model(obs_w, act_w, alpha, quantize=quantize)
    mse = action_mse(pred, act_w).mean()
    return action_loss_scale(model) * mse + vq_loss, mse, vq_loss, idx, z


def run_extraction(
    model: SkillModel, data: EpisodeData, args, opt, sched, gen, amp, writer, start: int = 0, save=None
) -> None:
    """Skill extraction (Algorithm 1, top): G, codebook and decoder on action MSE + L_VQ, an equal
    batch of windows per task. The quantiser (`model.vq`, through its interface) sets its codes from goal
    embeddings at --kmeans-init-step (continuous goals reach the decoder before that) and, after every
    quantised step, does its bookkeeping (the codebook's: re-seeding dead codes with --reseed-every).
    """
    H = model.H
    alpha = model.vq.commitment_weight(args.vq_alpha)
    batch = len(data.tasks) * args.batch_per_task
    model.train()
    t0, bar = time.time(), progress(range(start, args.extract_iters), desc="extract")
    for step in bar:
        if step == args.kmeans_init_step and model.use_vq:
            with torch.no_grad():  # the codes <- early goal embeddings
                ep, t = data.sample_per_task(max(4096 // len(data.tasks), 64), H, gen)
                z = torch.cat(
                    [
                        model.skill_input(*data.windows(ep[i : i + 4096], t[i : i + 4096], H)).float()
                        for i in range(0, len(ep), 4096)
                    ]
                )
                model.vq.init_codes(z, batch, gen)
                if model.multi_head and step > 0:
                    model.heads_from_first()
        quantize = step >= args.kmeans_init_step or not model.use_vq
        obs_w, act_w = data.windows(*data.sample_per_task(args.batch_per_task, H, gen), H)  # [B, H+1, S], [B, H, A]
        with amp:
            loss, mse, vq_loss, idx, z = extraction_loss(model, obs_w, act_w, alpha, quantize)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        sched.step()
        if quantize and model.use_vq:
            reseeded = model.vq.after_step(step, idx, z, gen, args)
            if reseeded:
                writer.add_scalar("charts/codes_reseeded", reseeded, step)
        if step % args.log_every == 0 or step == args.extract_iters - 1:
            check_finite(loss, "extraction (action MSE + L_VQ)", step)
            p = torch.bincount(idx.clamp_min(0), minlength=args.n_skills).float() / len(idx)  # -1: continuous
            perplexity = torch.exp(-(p * (p + 1e-10).log()).sum()).item()
            sps = (step + 1 - start) / (time.time() - t0)
            writer.add_scalar("losses/action_mse", mse.item(), step)
            writer.add_scalar("losses/vq_loss", vq_loss.item(), step)
            writer.add_scalar("charts/codes_in_use", int((p > 0).sum()), step)
            writer.add_scalar("charts/codebook_perplexity", perplexity, step)
            writer.add_scalar("charts/iters_per_second", sps, step)
            writer.add_scalar("charts/learning_rate", sched.get_last_lr()[0], step)
            bar.set_postfix(mse=f"{mse.item():.4f}", codes=int((p > 0).sum()), it_s=f"{sps:.1f}")
        if (step + 1) % args.save_every == 0 and save is not None:
            check_finite(loss, "extraction (action MSE + L_VQ)", step)
            save(step + 1)
    if start < args.extract_iters:
        print_rate("extraction", args.extract_iters - start, t0)


# ----------------------------------------------------------------------------------------------
# Labelling: every window gets its skill from the frozen encoder and codebook (Sec. 3.1, 3.2)
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def label_skills(
    model: SkillModel,
    obs: torch.Tensor,
    actions: torch.Tensor,
    starts: torch.Tensor,
    normalized: bool = False,
    chunk: int = 8192,
    embeddings: bool = False,
):
    """The skill of every window s_{t:t+H}, a_{t:t+H-1} with t in `starts` (Sec. 3.1 and 3.2).

    obs [E, 501, S] (raw unless normalized=True), actions [E, 500, A], starts [W] ->
    (skill index [E, W] (-1 for continuous skills), skill embedding [E, W, D] if `embeddings` else None).
    Frozen G and codebook; the code is chosen by `SkillModel.skill_input` + `quantize`, the same fp32
    path as in training, so labels and training batches agree for the same window.
    """
    model.eval()
    dev = model.obs_mean.device
    H = model.H
    idx_out, emb_out = [], []
    per_chunk = max(1, chunk // len(starts))
    for e0 in range(0, obs.shape[0], per_chunk):
        o = obs[e0 : e0 + per_chunk].to(dev)
        o = o if normalized else model.normalize(o)
        a = actions[e0 : e0 + o.shape[0]].to(dev)
        E, W = o.shape[0], len(starts)
        ar = torch.arange(H + 1, device=dev)
        t = starts.to(dev)[:, None] + ar  # [W, H+1]
        ow = o[:, t].reshape(E * W, H + 1, -1)  # [E*W, H+1, S]
        aw = a[:, t[:, :-1]].reshape(E * W, H, -1)  # [E*W, H, A]
        emb, idx, _ = model.quantize(model.skill_input(ow, aw), 0.0)
        idx_out.append(idx.view(E, W).cpu())
        if embeddings:
            emb_out.append(emb.float().view(E, W, -1).cpu())
    return torch.cat(idx_out), (torch.cat(emb_out) if embeddings else None)


def build_skill_index(labels: torch.Tensor, starts: torch.Tensor):
    """Window list sorted by skill class, for uniform-per-class sampling (Sec. 3.1 "resampling")."""
    E, W = labels.shape
    ep = torch.arange(E).repeat_interleave(W)
    t = starts.repeat(E)
    lab = labels.flatten()
    order = torch.argsort(lab, stable=True)
    classes, counts = torch.unique(lab, return_counts=True)
    offsets = torch.cumsum(counts, 0) - counts
    return ep[order], t[order], classes, counts, offsets


def index_windows_by_skill(model: SkillModel, data: EpisodeData):
    """Every window (stride 1) labelled with its skill by the frozen G and codebook (Sec. 3.1/3.2), and the
    windows indexed by skill on the data's device (build_skill_index). -> (labels [E, W], index)."""
    starts = torch.arange(0, EPISODE_LEN - model.H + 1)
    labels, _ = label_skills(model, data.obs, data.act, starts, normalized=True)  # [E, W]
    return labels, tuple(x.to(data.device) for x in build_skill_index(labels, starts))


def label_all_windows(model: SkillModel, data: EpisodeData, args, writer):
    """Label every window (stride 1) of the data with its skill, frozen G and codebook (Sec. 3.1/3.2), and
    index the windows by skill for enhancement's class-uniform sampling. Writes the task x skill
    distribution. -> (index, eval_sets): eval_sets holds up to 256 fixed windows per code for per-skill MSE."""
    labels, index = index_windows_by_skill(model, data)
    skill_distribution_outputs(
        labels=labels.clamp_min(0), task_of_ep=data.task_of_ep, tasks=data.tasks, M=args.n_skills,
        out_dir=args.output_dir, name="skill_distribution", writer=writer, step=args.extract_iters,
    )  # fmt: skip
    classes, counts = index[2], index[3]
    print(
        f"codes in use over the data: {len(classes)} of {args.n_skills}; windows per code: "
        f"{dict(zip(classes.tolist(), counts.tolist()))}"
    )
    return index, skill_eval_sets(index)


# ----------------------------------------------------------------------------------------------
# Skill enhancement (Algorithm 1, bottom): the decoder on batches uniform over skill classes
# ----------------------------------------------------------------------------------------------
def freeze_encoder_and_codebook(model: SkillModel) -> list:
    """Enhancement (and fine-tuning) train the decoder alone; returns its parameters."""
    for p in (
        list(model.goal_encoder.parameters())
        + list(model.vq.parameters())
        + (list(model.action_encoder.parameters()) if model.use_action_encoder else [])
    ):
        p.requires_grad_(False)
    model.vq.update_ema = False  # the EMA codebook moves only in extraction
    return [p for p in model.parameters() if p.requires_grad]


def sample_uniform_per_class(
    counts: torch.Tensor, offsets: torch.Tensor, batch: int, gen: torch.Generator
) -> torch.Tensor:
    """Positions in the class-sorted window list: class uniform, then a window uniform within it."""
    c = torch.randint(0, len(counts), (batch,), generator=gen, device=counts.device)
    return offsets[c] + (torch.rand(batch, generator=gen, device=counts.device) * counts[c]).long()


def enhancement_step(
    model: SkillModel, opt, params: list, data: EpisodeData, index: tuple, batch: int, args, gen, amp
) -> torch.Tensor:
    """One decoder-only step on windows sampled uniformly per skill class (Algorithm 1, bottom).

    index = build_skill_index(...) on the device; args needs no_resampling, grad_clip.
    """
    sorted_ep, sorted_t, _, counts, offsets = index
    if args.no_resampling:  # Table 2 ablation: windows uniform over the data
        pos = torch.randint(0, len(sorted_ep), (batch,), generator=gen, device=sorted_ep.device)
    else:
        pos = sample_uniform_per_class(counts, offsets, batch, gen)
    obs_w, act_w = data.windows(sorted_ep[pos], sorted_t[pos], model.H)
    with amp:
        pred = model(obs_w, act_w, 0.0)[0]  # the VQ loss is not used: G and the codebook are frozen
        mse = action_mse(pred, act_w).mean()
    opt.zero_grad(set_to_none=True)
    (action_loss_scale(model) * mse).backward()  # the extraction's scale
    torch.nn.utils.clip_grad_norm_(params, args.grad_clip)
    opt.step()
    return mse.detach()


def run_enhancement(
    model: SkillModel, data: EpisodeData, index, eval_sets, args, gen, amp, writer, start: int = 0, opt_state=None,
    save=None, snapshot=None, extract_opt=None,
):  # fmt: skip
    """Skill enhancement (Algorithm 1, bottom): G and the codebook frozen, the decoder alone retrained on
    batches drawn uniformly over skill classes (resampling; `--no-resampling`: uniformly over windows),
    the same batch size as extraction. -> the decoder's optimiser (for the checkpoint): a fresh AdamW, or
    with --enhance-optimizer continue the extraction's `extract_opt` (its frozen parameters get no gradient,
    so AdamW leaves them be)."""
    dec_params = freeze_encoder_and_codebook(model)
    if args.enhance_optimizer == "continue":
        opt_e = extract_opt
    else:
        opt_e = torch.optim.AdamW(dec_params, lr=args.lr, weight_decay=args.weight_decay)
    if opt_state is not None:
        opt_e.load_state_dict(opt_state)
    batch = len(data.tasks) * args.batch_per_task
    first, total_iters = max(start, args.extract_iters), args.extract_iters + args.enhance_iters
    model.train()
    t0, bar = time.time(), progress(range(first, total_iters), desc="enhance")
    for step in bar:
        mse = enhancement_step(
            model=model, opt=opt_e, params=dec_params, data=data, index=index, batch=batch, args=args, gen=gen, amp=amp
        )
        if step % args.log_every == 0 or step == total_iters - 1:
            check_finite(mse, "enhancement (action MSE)", step)
            sps = (step + 1 - first) / (time.time() - t0)
            writer.add_scalar("losses/enhance_action_mse", mse.item(), step)
            writer.add_scalar("charts/iters_per_second", sps, step)
            bar.set_postfix(mse=f"{mse.item():.4f}", it_s=f"{sps:.1f}")
        if step % (args.log_every * 10) == 0 or step == total_iters - 1:
            for k, v in per_skill_mse(model, data, eval_sets, amp, action_mse).items():
                writer.add_scalar(f"skills/mse_skill_{k:02d}", v, step)
        if (step + 1) % args.save_every == 0 and save is not None:
            check_finite(mse, "enhancement (action MSE)", step)
            save(step + 1, opt_e)
        if snapshot is not None and args.snapshot_every and (step + 1 - args.extract_iters) % args.snapshot_every == 0:
            snapshot(step + 1, opt_e)
    if total_iters > first:
        print_rate("enhancement", total_iters - first, t0)
    return opt_e


# ----------------------------------------------------------------------------------------------
# Checkpoints and the run
# ----------------------------------------------------------------------------------------------
def load_skill_model(path: str, device="cpu") -> tuple[SkillModel, dict]:
    ck = load_checkpoint(path, "skill_model")
    model = build_from_checkpoint(SkillModel, ck, path)
    model.to(device).eval()
    return model, ck


def model_config(args: Args, obs_dim: int) -> SkillModelConfig:
    """This run's SkillModelConfig: every config field from the Args field of the same name."""
    names = [f.name for f in fields(SkillModelConfig) if f.name not in ("obs_dim", "act_dim")]
    return SkillModelConfig(obs_dim=obs_dim, act_dim=ACT_DIM, **{n: getattr(args, n) for n in names})


def main(args: Args) -> None:
    check_skill_args(args)
    tasks, paths = resolve_tasks(args.tasks), skill_output_paths(args)
    ensure_writable(args.output_dir, "runs")
    device, amp, gen = setup(args)
    run, model, data, opt, sched, ck = start_skill_run(
        args, tasks, paths, device, gen, build_model=lambda obs_dim: SkillModel(model_config(args, obs_dim))
    )
    resumed_enhance = run.start and ck["stage"] == "enhance"
    writer = make_writer(args, f"{args.exp_name}__{args.seed}__{int(time.time())}")

    # skill extraction: G, codebook and decoder trained together (Algorithm 1, top)
    save = lambda step: save_atomic(run.checkpoint(model, step, "extract", opt, sched), paths["_last"])
    run_extraction(
        model=model, data=data, args=args, opt=opt, sched=sched, gen=gen, amp=amp, writer=writer, start=run.start,
        save=save,
    )  # fmt: skip
    # label every window (stride 1) with its skill: frozen G and codebook
    index, eval_sets = label_all_windows(model, data, args, writer)
    if run.start <= args.extract_iters:
        run.stats = extraction_stats(index, per_skill_mse(model, data, eval_sets, amp, action_mse))
        extracted = run.checkpoint(model, args.extract_iters, "extract", opt, sched)
        save_atomic(extracted, paths["_last"])  # first: a run stopped from here on resumes with these skills
        save_atomic(extracted, paths["_extract"])
        print(f"wrote {paths['_extract']} (train_policy.py can start now)")

    # skill enhancement: decoder only, batches uniform over skill classes (Algorithm 1, bottom)
    save = lambda step, opt_e: save_atomic(run.checkpoint(model, step, "enhance", opt_e), paths["_last"])
    snapshot = lambda step, opt_e: save_atomic(
        run.checkpoint(model, step, "enhance", opt_e),
        os.path.join(args.output_dir, f"skills_enhance_{step - args.extract_iters}.pt"),
    )
    opt_e = run_enhancement(
        model=model, data=data, index=index, eval_sets=eval_sets, args=args, gen=gen, amp=amp, writer=writer,
        start=run.start, opt_state=ck["optimizer"] if resumed_enhance else None, save=save, snapshot=snapshot,
        extract_opt=opt,
    )  # fmt: skip
    finish_skill_run(
        run, model, per_skill_mse(model, data, eval_sets, amp, action_mse), paths=paths, opts=(opt_e, opt, sched)
    )
    report_peak_memory(device)
    writer.close()


if __name__ == "__main__":
    cli(main, Args)
