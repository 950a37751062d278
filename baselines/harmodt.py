"""HarmoDT baseline: a multi-task decision transformer whose shared weights each task sees through its own mask.

Reads:  `<data-dir>/<task>.npz`, through train_policy.py's data pipeline: the batches, return-to-go, prompts and
        state normalisation of its flat DT baselines.
Writes: `<output-dir>/policy.pt` (checkpoint policy "harmodt", train_policy.policy_checkpoint's schema, so
        evaluate.py and scripts/learning_curve.py deploy it unchanged; the masks are a buffer of the model),
        `policy_last.pt` for --resume, `policy_<iteration>.pt` with --snapshot-every, TensorBoard logs in `runs/`.

Paper: Hu et al., "HarmoDT: Harmony Multi-Task Decision Transformer for Offline Reinforcement Learning", ICML 2024,
Sec. 4 (a bi-level problem: the inner level trains the shared weights theta through each task's mask m_i, the
outer level moves the masks towards each task's "harmony subspace"). The update rule and every value below are
those of the authors' code, github.com/charleshsc/HarmoDT (main.py, prompt_dt/fl_utils.py,
prompt_dt/prompt_seq_trainer.py); the paper's PDF was not at hand, so equations are named, not numbered.

    masks   m_i in {0, 1}^P over all P weights of the network, one per task, drawn at random with Erdos-Renyi-
            kernel densities, 1 - sparsity overall (official `ERK_maskinit`)
    inner   iteration j trains task i = j mod N alone, on a batch of its sequences: the forward runs through
            theta * m_i (the embeddings and the action head unmasked, official `apply_mask_model`), the
            gradient is clipped (0.25) and masked, AdamW steps (lr 1e-4), and the entries outside m_i are put
            back (official `load_original_parameters`): task i moves only its own subset of the weights
    outer   every --mask-interval iterations, with g_i task i's masked gradient at theta * m_i (a fresh batch):
              harmony direction  gbar = mean_i g_i
              agreement          a_i = gbar * g_i                  (< 0: task i conflicts with the others there)
              prune              the k_t entries with m_i = 1 of lowest  gamma * a_i + g_i^2  (conflicting, and
                                 unimportant to task i by the diagonal Fisher g_i^2)
              revive             the k_t entries with m_i = 0 of highest a_i
            k_t = int(k_max - (k_max - k_min) (1 + cos(2 pi t / T)) / 2)  (official main.py `cosine_annealing`):
            k_min (0) at the start, the implicit warm-up, k_max halfway, k_min again at the end

Deployment: each task's masked weights are built once when the model is put in eval mode (`deployed`), so an
evaluation step costs Prompt-DT's forward per task, not a mask product per step.

Builds on stage 3 (train_policy.py): SeqPolicy as Prompt-DT (MTDT with --no-prompt), its data pipeline, sampler,
training loop, checkpoint and resume; stage 2's optimiser.

Run:  python baselines/harmodt.py --tasks mt10            (official HarmoDT values, the baselines' shared sizes)
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from typing import Literal

import torch
import torch.nn as nn
from torch.func import functional_call

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import goskill_run as gr  # noqa: E402
import train_policy as tp  # noqa: E402 (after the sys.path line above)
from goskill_env import resolve_tasks  # noqa: E402
from goskill_utils import (  # noqa: E402
    cli,
    make_writer,
    report_peak_memory,
    require,
    require_counts,
    save_atomic,
)


@dataclass
class Args(tp.Args):
    """train_policy.py's flags for every setting the baselines share (sizes, data, batches, iterations,
    checkpoints), then HarmoDT's own; the optimiser's values are the official HarmoDT's."""

    exp_name: str = "harmodt"
    """the name of this experiment (TensorBoard run name prefix)"""
    policy: Literal["harmodt"] = "harmodt"
    """fixed: the checkpoint's policy name"""
    lr: float = 1e-4
    """AdamW learning rate (official --learning_rate 1e-4)"""
    grad_clip: float = 0.25
    """gradient-norm clip (official 0.25)"""
    warmup_steps: int = 10_000
    """linear learning-rate warm-up (official 1e4 of its 1e6 iterations; scale it with --iters)"""
    prompt: bool = True
    """Prompt-DT's network, as the official HarmoDT (its code builds on Prompt-DT's); --no-prompt: MTDT's"""
    sparsity: float = 0.2
    """share of the weights each task's mask turns off (official --sparsity 0.2: ERK density 0.8)"""
    mask_interval: int = 500
    """outer level: update the masks every this many iterations (official --mask_interval 500)"""
    mask_changes_max: int = 100
    """k_max: entries each task's mask prunes, and revives, at an update halfway through training (official --eta_max
    100, of all P weights); the schedule spans --iters, so --resume with the run's --iters"""
    mask_changes_min: int = 0
    """k_min: the same at the start and the end of training (official --eta_min 0: the first updates change nothing,
    the warm-up)"""
    harmony_gamma: float = 10.0
    """gamma: weight of the agreement a_i against the Fisher term g_i^2 in the prune score (official --gamma 10,
    --select fisher)"""


# the official forward masks every weight but the embeddings and the prediction heads (names with "embed" or
# "predict", official `apply_mask_model`): here the transformer blocks and the final LayerNorm; the update masks
# (what a task's step may move) cover every weight
FORWARD_MASKED = ("transformer.blocks.", "transformer.ln_f.")


# ----------------------------------------------------------------------------------------------
# Model: SeqPolicy with one binary mask per task over its weights
# ----------------------------------------------------------------------------------------------
@dataclass
class HarmoConfig(tp.PolicyConfig):
    """SeqPolicy's config (Prompt-DT's, MTDT's with --no-prompt) and the number of task masks."""

    use_prompt: bool = True
    n_tasks: int = 1


class Policy(nn.Module):
    """A SeqPolicy `dt` whose weights task i sees as theta * m_i (the embeddings and the head as theta);
    `masks` [N, P] (bool, over all P weights in `dt.named_parameters()` order) is a buffer, so it is saved and
    loaded with the weights."""

    config_class = HarmoConfig

    def __init__(self, cfg: HarmoConfig):
        super().__init__()
        self.cfg = cfg
        self.dt = tp.SeqPolicy(cfg)
        self.K, self.token_dim, self.max_timestep = cfg.context_len, cfg.token_dim, cfg.max_timestep  # evaluate.py
        self.output = "action"
        self.names = [n for n, _ in self.dt.named_parameters()]
        self.shapes = [p.shape for _, p in self.dt.named_parameters()]
        self.forward_masked = [n.startswith(FORWARD_MASKED) for n in self.names]
        self.register_buffer("masks", torch.ones(cfg.n_tasks, sum(math.prod(s) for s in self.shapes), dtype=torch.bool))
        self.deployed = None  # eval mode: each task's masked weights, built once (`weights`)

    def task_masks(self, task: int) -> list[torch.Tensor]:
        """m_task split into one mask per weight, each in its weight's shape."""
        return [m.view(s) for m, s in zip(self.masks[task].split([math.prod(s) for s in self.shapes]), self.shapes)]

    def masked_weights(self, task: int, params: list[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """The weights task `task` runs through, by name: theta * m_task where the forward is masked, theta
        elsewhere (`params`: these tensors in place of theta)."""
        params = [p for _, p in self.dt.named_parameters()] if params is None else params
        return {
            n: p * m if fm else p for n, p, m, fm in zip(self.names, params, self.task_masks(task), self.forward_masked)
        }

    def train(self, mode: bool = True):
        self.deployed = None  # the weights will move: the deployed ones are built afresh at the next eval forward
        return super().train(mode)

    def weights(self, task: int) -> dict[str, torch.Tensor]:
        """Task `task`'s weights for a forward: in eval mode built once per task and kept, while training anew."""
        if self.training:
            return self.masked_weights(task)
        if self.deployed is None:
            with torch.no_grad():
                self.deployed = [self.masked_weights(t) for t in range(self.cfg.n_tasks)]
        return self.deployed[task]

    def _load_from_state_dict(self, *a, **kw):
        self.deployed = None  # new weights or masks
        return super()._load_from_state_dict(*a, **kw)

    def run(self, task: int, hist: tuple, prompt: tuple | None, weights: dict | None = None) -> torch.Tensor:
        """SeqPolicy's forward for sequences of one task, with its masked weights (or the given ones)."""
        weights = self.weights(task) if weights is None else weights
        return functional_call(self.dt, weights, (hist, prompt if self.dt.use_prompt else None))

    def forward(self, hist: tuple, prompt: tuple | None = None, task: torch.Tensor | None = None) -> torch.Tensor:
        """hist / prompt = (rtg, states, actions, timesteps), task [B] (a batch may mix tasks) -> tanh actions
        [B, L, A], each sequence through its own task's mask."""
        preds, rows = [], []
        for t in task.unique().tolist():
            r = (task == t).nonzero().squeeze(1)
            preds.append(
                self.run(t, tuple(x[r] for x in hist), None if prompt is None else tuple(x[r] for x in prompt))
            )
            rows.append(r)
        return torch.cat(preds)[torch.cat(rows).argsort()]  # back to the batch's order


# ----------------------------------------------------------------------------------------------
# Masks: initialisation and the outer-level update
# ----------------------------------------------------------------------------------------------
def erk_masks(shapes: list, density: float, n_tasks: int, gen: torch.Generator) -> torch.Tensor:
    """Random masks [n_tasks, P], one independent draw per task (official `ERK_maskinit`, mode "random").

    Erdos-Renyi kernel: a weight of shape (n_out, n_in) keeps each entry with probability
    eps * (n_out + n_in) / (n_out * n_in), eps chosen so that all weights together keep `density`; a weight whose
    probability would exceed 1 is kept dense (the 1-D ones, biases and LayerNorms, first) and eps is chosen again."""
    n = [math.prod(s) for s in shapes]
    raw = [sum(s) / k for s, k in zip(shapes, n)]
    dense: set[int] = set()
    while len(dense) < len(n):
        sparse = [i for i in range(len(n)) if i not in dense]
        eps = (density * sum(n) - sum(n[i] for i in dense)) / sum(raw[i] * n[i] for i in sparse)
        top = max(raw[i] for i in sparse)
        if eps * top <= 1:
            break
        dense |= {i for i in sparse if raw[i] == top}
    prob = torch.cat([torch.full((k,), 1.0 if i in dense else eps * raw[i]) for i, k in enumerate(n)])
    return torch.rand(n_tasks, len(prob), generator=gen) < prob


def mask_changes(step: int, args: Args) -> int:
    """k_t, entries pruned (and revived) per task at the update after iteration `step` (official main.py
    `cosine_annealing(iter / max_iters)`, iter the 0-based index of the iteration just done)."""
    lo, hi, alpha = args.mask_changes_min, args.mask_changes_max, (step - 1) / args.iters
    return int(hi + 0.5 * (lo - hi) * (1 + math.cos(2 * math.pi * alpha)))


def harmony_update(masks: torch.Tensor, grads: torch.Tensor, k: int, gamma: float) -> torch.Tensor:
    """The outer-level step (official `mask_dead_harmo` + `mask_generate_harmo`): masks [N, P] bool, grads g_i [N, P]
    (task i's masked gradient, `task_gradient`) -> new masks; every task prunes k active entries and revives k
    inactive ones, so its density stays as it was."""
    g_mean = grads.mean(0)  # gbar = mean_i g_i, the tasks' harmony direction  [P]
    agree = g_mean * grads  # a_i = gbar * g_i: > 0 where task i pulls with the others  [N, P]
    # as officially, g_i is 0 at task i's inactive forward-masked entries, so its revivals go first to the inactive
    # embedding and head entries where a_i > 0. Deviation: the official mean is accumulated in place into the first
    # task's gradient, which it then uses as that task's g_i; here every task scores with its own gradient.
    prune_score = gamma * agree + grads.pow(2)  # low: conflicting with the others, unimportant to task i (Fisher)
    k = min(k, int(masks.sum(1).min()), int((~masks).sum(1).min()))
    prune = prune_score.masked_fill(~masks, math.inf).topk(k, 1, largest=False).indices  # [N, k], among m_i = 1
    revive = agree.masked_fill(masks, -math.inf).topk(k, 1).indices  # [N, k], among m_i = 0
    return masks.scatter(1, prune, False).scatter(1, revive, True)


# ----------------------------------------------------------------------------------------------
# Training: one task per iteration (inner level), the mask update (outer level)
# ----------------------------------------------------------------------------------------------
def task_gradient(model: Policy, task: int, batch: tuple, args: Args, amp) -> tuple[torch.Tensor, list]:
    """Task `task`'s loss on its `batch` and its gradient, one tensor per weight, as the official step computes
    it (`train_step_mix`, `update_gradient`): the action MSE (the mean over positions and action dimensions) at
    the effective weights theta * m_i, clipped to --grad-clip over all weights, then masked where the forward is
    (`apply_mask_grad`)."""
    hist, prompt, target, mask, _ = batch
    eff = {n: w.detach().requires_grad_() for n, w in model.masked_weights(task).items()}
    with amp:
        pred = model.run(task, hist, prompt, eff)
        loss = (tp.policy_loss(model, pred, target, 0.0) * mask).sum() / (mask.sum() * target.shape[-1])
    grads = torch.autograd.grad(loss, list(eff.values()))
    scale = (args.grad_clip / (torch.cat([g.flatten() for g in grads]).norm() + 1e-6)).clamp(max=1.0)
    masks = model.task_masks(task)  # clip_grad_norm_'s factor, then the forward's masks
    grads = [g * scale * m if fm else g * scale for g, m, fm in zip(grads, masks, model.forward_masked)]
    return loss.detach(), grads


def harmo_step(model: Policy, opt, sched, sampler, args: Args, gen, amp, step: int):
    """Inner level, iteration `step` (train_loop's step_fn): task i = step mod N on --batch-per-task of its
    sequences; AdamW on its masked gradient, then every entry outside m_i is put back (official
    `load_original_parameters`), embeddings and head included."""
    task = step % model.cfg.n_tasks
    batch = sampler.sample(args.batch_per_task, gen, only=task)
    loss, grads = task_gradient(model, task, batch, args, amp)
    params = [p for _, p in model.dt.named_parameters()]
    before = [p.detach().clone() for p in params]
    for p, g in zip(params, grads):
        p.grad = g.to(p.dtype)
    opt.step()
    sched.step()
    with torch.no_grad():
        for p, old, m in zip(params, before, model.task_masks(task)):
            p.copy_(torch.where(m, p, old))
    return loss, None, batch[2], batch[3]


def task_gradients(model: Policy, sampler: tp.SequenceSampler, args: Args, gen, amp) -> torch.Tensor:
    """g_i [N, P]: every task's masked gradient on a fresh batch of its sequences (official `update_gradient`)."""
    grads = []
    for t in range(model.cfg.n_tasks):
        _, g = task_gradient(model, t, sampler.sample(args.batch_per_task, gen, only=t), args, amp)
        grads.append(torch.cat([x.flatten() for x in g]).float())
    return torch.stack(grads)


def check_args(args: Args) -> None:
    gr.check_policy_args(args)
    require(0 <= args.sparsity < 1, "--sparsity", args.sparsity, "a fraction in [0, 1)")
    require_counts(("--mask-interval", args.mask_interval))
    require_counts(
        ("--mask-changes-min", args.mask_changes_min), ("--mask-changes-max", args.mask_changes_max), minimum=0
    )
    require(
        args.mask_changes_min <= args.mask_changes_max, "--mask-changes-min", args.mask_changes_min,
        f"at most --mask-changes-max {args.mask_changes_max}",
    )  # fmt: skip
    require(args.harmony_gamma >= 0, "--harmony-gamma", args.harmony_gamma, "a weight >= 0")


def initial_masks(model: Policy, args: Args) -> torch.Tensor:
    return erk_masks(model.shapes, 1 - args.sparsity, model.cfg.n_tasks, torch.Generator().manual_seed(args.seed))


def main(args: Args) -> None:
    check_args(args)
    tasks = resolve_tasks(args.tasks)
    last, device, amp, gen = gr.start_policy_run(args)
    run = tp.prepare(args, tasks, device, None)
    # the network, prompts and sampler of --policy prompt-dt (mtdt with --no-prompt): the same initial weights
    base = replace(args, policy="prompt-dt" if args.prompt else "mtdt")
    prompts, sampler, dt = tp.build_training(base, run, tasks, device)
    model = Policy(HarmoConfig(**asdict(dt.cfg), n_tasks=len(tasks))).to(device)
    model.dt.load_state_dict(dt.state_dict())
    model.masks.copy_(initial_masks(model, args))
    print(f"harmodt: {len(tasks)} masks over {model.masks.shape[1]} weights, density {model.masks.float().mean():.3f}")
    opt, sched = gr.make_optimizer(model, args)
    start = 0
    if args.resume:
        start = gr.resume_policy(
            last=last, model=model, opt=opt, sched=sched, gen=gen, args=args, tasks=tasks, skill_ck=None
        )
    writer = make_writer(args, f"{args.exp_name}__{args.seed}__{int(time.time())}")
    ckpt = lambda step: gr.policy_checkpoint(
        model=model, opt=opt, sched=sched, args=args, tasks=tasks, prompts=prompts,
        target_returns=prompts["target_return"], mean=run.mean, std=run.std, horizon=run.horizon,
        skill_ck=None, benchmark_seed=run.benchmark_seed, step=step,
        extra={"generator": gen.get_state(), "torch_rng": torch.get_rng_state()},
    )  # fmt: skip

    def outer_level(step: int) -> None:  # every --mask-interval: move the masks towards each task's harmony subspace
        k = mask_changes(step, args)
        if k > 0:
            grads = task_gradients(model, sampler, args, gen, amp)
            model.masks.copy_(harmony_update(model.masks, grads, k, args.harmony_gamma))
        writer.add_scalar("charts/mask_changes", k, step)

    tp.train_loop(
        args, model, opt, sched, sampler, gen=gen, amp=amp, start=start, writer=writer,
        save=gr.checkpoint_saver(ckpt, last, args), name="harmodt", hook=outer_level, hook_every=args.mask_interval,
        step_fn=harmo_step,
    )  # fmt: skip
    moved = (model.masks.cpu() != initial_masks(model, args)).float().mean(1)  # entries no longer as drawn
    print(f"harmodt: the masks moved {100 * moved.mean():.2f} % of their entries (per task {moved.min():.4f} to "
          f"{moved.max():.4f})")  # fmt: skip
    save_atomic(ckpt(max(start, args.iters)), os.path.join(args.output_dir, "policy.pt"))
    print(f"wrote {os.path.join(args.output_dir, 'policy.pt')}")
    report_peak_memory(device)
    writer.close()


if __name__ == "__main__":
    cli(main, Args)
