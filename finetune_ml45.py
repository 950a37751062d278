"""Stage 5 of GO-Skill: transfer to MetaWorld ML45's five held-out tasks.

Reads:  the pre-trained skill checkpoint (`checkpoints/skills.pt`) and policy checkpoint
        (`checkpoints/policy.pt`), both trained with `--tasks ml45-train`, and the held-out tasks'
        datasets (`<data-dir>/<task>.npz` for --tasks ml45-test).
Writes: `<output-dir>/skills.pt` and `<output-dir>/policy.pt` (loadable by evaluate.py),
        `<output-dir>/results.json|md` (final evaluation, as evaluate.py writes it),
        `<output-dir>/curve.json` (success and return at every --eval-every), TensorBoard logs.

Paper: Sec. 3.4 and 5.5, Figure 8. With the goal encoder and the codebook frozen, the held-out
tasks' trajectories are labelled with the pre-trained skills and segmented as in train_policy.py,
prompts are built for the new tasks, and then the skill decoder (enhancement with per-skill
resampling) and the skill-based policy are fine-tuned side by side for --iters (paper: 3000).

Fine-tuning data (paper: "exclusively Near-Optimal expert trajectories", whatever the quality of
the pre-training data): the last --expert-fraction of each task's episodes in collection order,
i.e. the expert end of the random -> expert progression. With scripted data (noise decaying from
1.0 to 0.0) the default 0.2 keeps the episodes with noise std <= ~0.2; with SAC-Replay, the
converged agent's last episodes.

`--from-scratch` trains the same two models with the same iterations and no pre-training:
randomly initialised models of the same sizes; the skill model is first extracted on the held-out
tasks for --scratch-extract-iters (default 30 % of --iters, the paper's 3:7 split; extra steps
the fine-tuned run does not get), then decoder and policy train side by side for --iters.

Builds on the steps it runs again on the held-out tasks: stage 2 (the skill model and its config, labelling
and per-skill index, the frozen encoder + codebook, enhancement steps; extraction for --from-scratch),
stage 3 (decision sequences, prompts, the sampler, the policy step and checkpoint) and stage 4 (the deployed
agent and the evaluation).

Run:  python finetune_ml45.py --skill-checkpoint checkpoints/skills.pt --policy-checkpoint checkpoints/policy.pt
"""

from __future__ import annotations

import dataclasses
import os
import time
import uuid
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

import extract_skills as es
import goskill_run as gr
import train_policy as tp
from evaluate import SeqAgent, evaluate_and_write, run_episodes, summarize
from goskill_env import resolve_tasks
from goskill_utils import (
    CheckpointError,
    GoSkillError,
    cli,
    config_from_dict,
    data_fingerprint,
    ensure_writable,
    load_datasets,
    make_writer,
    pooled_stats,
    print_rate,
    require,
    require_counts,
    require_obs_dim,
    require_same_skill_set,
    save_atomic,
    setup,
    write_json,
)


@dataclass
class Args:
    exp_name: str = "finetune_ml45"
    """the name of this experiment (TensorBoard run name prefix)"""
    seed: int = 1
    """seed of batch sampling (and initialisation with --from-scratch)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when available"""
    bf16: bool = True
    """bf16 autocast of training on CUDA and on CPUs with native bf16; --no-bf16: fp32"""
    track: bool = False
    """mirror the TensorBoard logs to Weights & Biases (`pip install wandb`; project $WANDB_PROJECT or go-skill)"""
    output_dir: str = "checkpoints/finetune"
    """folder for the fine-tuned checkpoints, results.json and curve.json"""
    data_dir: str = "data"
    """folder with the held-out tasks' `<task>.npz`"""
    skill_checkpoint: str = "checkpoints/skills.pt"
    """pre-trained skill model (final, after enhancement)"""
    policy_checkpoint: str = "checkpoints/policy.pt"
    """pre-trained policy"""
    tasks: str = "ml45-test"
    """held-out tasks to adapt to"""

    expert_fraction: float = 0.2
    """fine-tuning data: the last fraction of each task's episodes in collection order (the expert end)"""
    iters: int = 3000
    """fine-tuning iterations; each is one decoder step and one policy step (paper: 3000)"""
    lr: float = 3e-4
    """AdamW learning rate of both models"""
    warmup_steps: int = 100
    """linear learning-rate warm-up"""
    batch_per_task: int | None = None
    """policy sequences per task (default: the pre-trained policy's); the decoder batch is 2x this per task"""
    eval_every: int = 500
    """evaluate the held-out tasks every this many iterations (official code: 500)"""
    episodes_per_task: int = 50
    """evaluation episodes per task, each on a fresh random position (evaluate.py's protocol)"""
    goals: Literal["random", "fixed"] = "random"
    """evaluation positions: random (the paper's setting) or MetaWorld's 50 fixed goals"""
    envs_per_task: int = 10
    """env instances per task stepped together during evaluation"""
    from_scratch: bool = False
    """no pre-training: fresh models of the same sizes, extraction on the held-out tasks first"""
    scratch_extract_iters: int | None = None
    """--from-scratch: extraction iterations before the side-by-side phase (default 30 % of --iters)"""
    allow_pretrain_overlap: bool = False
    """allow held-out tasks that the pre-trained checkpoints were trained on (warns instead of stopping)"""


def expert_slice(d: dict, fraction: float) -> dict:
    """The last `fraction` of a task's episodes in collection order (at least one)."""
    n = d["rewards"].shape[0]
    k = max(1, int(round(fraction * n)))
    return {key: (v[n - k :] if isinstance(v, np.ndarray) else v) for key, v in d.items()}


def check_args(args: Args) -> None:
    """Every flag in range before any work: one line naming the flag, the value and what is allowed."""
    require(0 < args.expert_fraction <= 1, "--expert-fraction", args.expert_fraction, "a value in (0, 1]")
    require_counts(
        ("--iters", args.iters),
        ("--eval-every", args.eval_every),
        ("--episodes-per-task", args.episodes_per_task),
        ("--envs-per-task", args.envs_per_task),
    )
    if args.scratch_extract_iters is not None:
        require_counts(("--scratch-extract-iters", args.scratch_extract_iters), minimum=0)


def check_inputs(args: Args, tasks: list[str], skill_ck: dict, policy_ck: dict, data: dict) -> None:
    """The two pre-trained checkpoints and the held-out data fit together, or one line says what does not."""
    if policy_ck["policy"] != "go-skill":
        raise CheckpointError(
            f"{args.policy_checkpoint}: field 'policy': expected 'go-skill', found "
            f"{policy_ck['policy']!r} (this stage fine-tunes the skill decoder and the skill policy)"
        )
    require_same_skill_set(policy_ck, args.policy_checkpoint, skill_ck["skill_set_id"], args.skill_checkpoint)
    overlap = sorted(set(tasks) & (set(skill_ck["tasks"]) | set(policy_ck["tasks"])))
    if overlap:
        msg = f"{args.policy_checkpoint}: field 'tasks': held-out task(s) {', '.join(overlap)} were in pre-training"
        if not args.allow_pretrain_overlap:
            raise GoSkillError(msg + " (pass --allow-pretrain-overlap to fine-tune anyway)")
        print(f"warning: {msg}")
    require_obs_dim(skill_ck, args.skill_checkpoint, data)


def curve_point(step: int, res: dict) -> dict:
    """One entry of curve.json: the evaluation after `step` fine-tuning iterations."""
    keys = ("mean_success_rate", "mean_return", "tasks")
    return {"iteration": step, **{k: res[k] for k in keys}}


def pretrained_args(args: Args, skill_ck: dict, policy_ck: dict):
    """The pre-trained runs' own args (sizes, loss settings, the policy's batch) with this run's lr, seed, data."""
    this_run = dict(lr=args.lr, seed=args.seed, tasks=args.tasks, data_dir=args.data_dir, data_quality="near-optimal")
    skill_args = dataclasses.replace(es.Args(**skill_ck["args"]), **this_run)
    policy_args = dataclasses.replace(
        tp.Args(**policy_ck["args"]),
        **this_run,
        warmup_steps=args.warmup_steps,
        batch_per_task=args.batch_per_task or policy_ck["args"]["batch_per_task"],
    )
    return skill_args, policy_args


def from_scratch(
    args: Args, skill_ck: dict, policy_ck: dict, skill_args, data: dict, tasks: list[str], device, gen, amp, writer
):
    """--from-scratch: fresh models of the pre-trained sizes, normalised on the held-out data, and skills extracted
    there for --scratch-extract-iters (default 30 % of --iters). -> (skill model, policy, obs mean, obs std)."""
    torch.manual_seed(args.seed)
    skill_model = es.SkillModel(config_from_dict(es.SkillModelConfig, skill_ck["model_args"], args.skill_checkpoint))
    skill_model.to(device)
    mean, std, act_std = pooled_stats(data)
    skill_model.set_normalization(mean, std, act_std)
    policy = tp.SeqPolicy(config_from_dict(tp.PolicyConfig, policy_ck["model_args"], args.policy_checkpoint))
    policy.to(device)
    n_ex = args.scratch_extract_iters if args.scratch_extract_iters is not None else int(0.3 * args.iters)
    extract_args = dataclasses.replace(
        skill_args,
        extract_iters=n_ex,
        kmeans_init_step=min(skill_args.kmeans_init_step, n_ex // 3),
        reseed_every=min(skill_args.reseed_every, max(1, n_ex // 5)),
        warmup_steps=args.warmup_steps,
        save_every=10**9,
    )
    ep_data = es.EpisodeData(data, tasks, mean, std, device)
    opt, sched = gr.make_optimizer(skill_model, extract_args)  # extract_args: this run's lr and warm-up
    es.run_extraction(
        model=skill_model, data=ep_data, args=extract_args, opt=opt, sched=sched, gen=gen, amp=amp, writer=writer
    )
    print(f"from scratch: extracted skills on the held-out tasks for {n_ex} iterations")
    return skill_model, policy, mean, std


@dataclass
class FineTuneRun:
    """The pair being fine-tuned and what its checkpoints and evaluations record."""

    args: Args
    tasks: list
    skill_model: es.SkillModel
    policy: tp.SeqPolicy
    skill_args: es.Args
    policy_args: tp.Args
    mean: torch.Tensor
    std: torch.Tensor
    skill_set_id: str
    benchmark_seed: int
    fingerprint: dict  # the held-out data (goskill_utils.data_fingerprint)
    gen: torch.Generator
    device: torch.device
    writer: object
    prompts: dict = None
    opt_d: torch.optim.Optimizer = None  # the decoder's
    opt_p: torch.optim.Optimizer = None  # the policy's, with its warm-up schedule sched_p
    sched_p: object = None

    def policy_checkpoint(self, step: int) -> dict:
        """Stage 3's checkpoint (train_policy.policy_checkpoint) of the fine-tuned policy, plus where it came from."""
        return gr.policy_checkpoint(
            model=self.policy, opt=self.opt_p, sched=self.sched_p, args=self.policy_args, tasks=self.tasks,
            prompts=self.prompts, target_returns=self.prompts["target_return"], mean=self.mean, std=self.std,
            horizon=self.skill_model.H, skill_ck={"skill_set_id": self.skill_set_id},
            benchmark_seed=self.benchmark_seed, step=step,
            extra={"finetune_args": asdict(self.args), "pretrained_policy": self.args.policy_checkpoint},
        )  # fmt: skip

    def skill_checkpoint(self, step: int) -> dict:
        """Stage 2's checkpoint (extract_skills.SkillRun) of the fine-tuned decoder on the held-out data, plus
        where it was fine-tuned from."""
        run = gr.SkillRun(
            args=self.skill_args, tasks=self.tasks, model_args=asdict(self.skill_model.cfg), mean=self.mean,
            std=self.std, benchmark_seed=self.benchmark_seed, fingerprint=self.fingerprint,
            skill_set_id=self.skill_set_id, gen=self.gen, stats={},
        )  # fmt: skip
        origin = {"finetune_args": asdict(self.args), "pretrained_skills": self.args.skill_checkpoint}
        return {**run.checkpoint(self.skill_model, step, "enhance", self.opt_d), **origin}

    def agent(self, policy_ck: dict) -> SeqAgent:
        """The deployed pair (evaluation mode; the caller switches back to training); policy_ck: policy_checkpoint."""
        return SeqAgent(
            policy=self.policy.eval(),
            policy_ck=policy_ck,
            skill_model=self.skill_model.eval(),
            target_return=None,
            device=self.device,
            seed=self.args.seed,
        )

    def evaluate(self, step: int) -> dict:
        """One point of the curve: evaluate.py's protocol on the held-out tasks, logged and printed."""
        a = self.args
        raw = run_episodes(
            agent=self.agent(self.policy_checkpoint(step)),
            tasks=self.tasks,
            episodes_per_task=a.episodes_per_task,
            benchmark_seed=self.benchmark_seed,
            envs_per_task=a.envs_per_task,
            seed=a.seed,
            goals=a.goals,
        )
        res = summarize(raw["tasks"])
        self.policy.train(), self.skill_model.train()
        self.writer.add_scalar("eval/mean_success_rate", res["mean_success_rate"], step)
        self.writer.add_scalar("eval/mean_return", res["mean_return"], step)
        print(f"iteration {step}: success {res['mean_success_rate']:.3f} return {res['mean_return']:.1f}")
        return curve_point(step, res)


def prepare_training(run: FineTuneRun, data: dict, policy_ck: dict):
    """Frozen encoder + codebook: label every window for enhancement and every decision point for the policy,
    build the held-out prompts, and the two optimisers. -> (episode data, skill index, decoder params, sampler)."""
    model, policy_args, device = run.skill_model, run.policy_args, run.device
    ep_data = es.EpisodeData(data, run.tasks, run.mean, run.std, device)
    _, index = es.index_windows_by_skill(model, ep_data)
    print(f"skills in the held-out data: {dict(zip(index[2].tolist(), index[3].tolist()))}")
    dec_params = es.freeze_encoder_and_codebook(model)
    run.opt_d = torch.optim.AdamW(dec_params, lr=run.args.lr, weight_decay=run.skill_args.weight_decay)
    seqs = {
        t: tp.build_sequences(
            kind=policy_ck["policy"],
            data=data[t],
            skill_model=model,
            obs_mean=run.mean,
            obs_std=run.std,
            return_scale=policy_args.return_scale,
            horizon=model.H,
        )
        for t in run.tasks
    }
    token_table = tp.token_table_of(model)
    run.prompts = tp.make_prompts(seqs, policy_args.prompt_len, policy_args.prompt_top_episodes, token_table)
    sampler = tp.SequenceSampler(
        seqs=seqs,
        prompts=run.prompts,
        K=policy_args.context_len,
        augment=policy_args.augment,
        device=device,
        token_table=token_table,
        past_end=policy_args.windows_past_end,
    )
    run.opt_p, run.sched_p = gr.make_optimizer(run.policy, policy_args)
    return ep_data, index, dec_params, sampler


def finetune_side_by_side(run: FineTuneRun, ep_data, index, dec_params, sampler, gen, amp) -> list:
    """Sec. 3.4: each iteration one decoder step with per-skill resampling (enhancement_step) and one policy
    step; evaluated at 0 and every --eval-every. -> the curve so far (the final point is added by the caller)."""
    args, model, policy = run.args, run.skill_model, run.policy
    dec_batch = len(run.tasks) * 2 * run.policy_args.batch_per_task
    curve, t0 = [run.evaluate(0)], time.time()
    model.train(), policy.train()
    for it in range(1, args.iters + 1):
        mse = es.enhancement_step(
            model=model,
            opt=run.opt_d,
            params=dec_params,
            data=ep_data,
            index=index,
            batch=dec_batch,
            args=run.skill_args,
            gen=gen,
            amp=amp,
        )
        loss = tp.policy_step(
            model=policy, opt=run.opt_p, sched=run.sched_p, sampler=sampler, args=run.policy_args, gen=gen, amp=amp
        )[0]
        if it % 50 == 0 or it == 1:
            run.writer.add_scalar("losses/decoder_action_mse", mse.item(), it)
            run.writer.add_scalar("losses/policy_loss", loss.item(), it)
        if it % args.eval_every == 0 and it < args.iters:
            curve.append(run.evaluate(it))
    print_rate("fine-tuning", args.iters, t0)
    return curve


def write_outputs(run: FineTuneRun, curve: list) -> None:
    """skills.pt, policy.pt, the final evaluation (results.json|md, as evaluate.py writes it) and curve.json."""
    args, out = run.args, run.args.output_dir
    os.makedirs(out, exist_ok=True)
    paths = {name: os.path.join(out, f"{name}.pt") for name in ("skills", "policy")}
    policy_ck = run.policy_checkpoint(args.iters)
    save_atomic(run.skill_checkpoint(args.iters), paths["skills"])
    save_atomic(policy_ck, paths["policy"])
    info = {
        "skill_checkpoint": paths["skills"], "policy_checkpoint": paths["policy"], "from_scratch": args.from_scratch,
        "pretrained_skill_checkpoint": args.skill_checkpoint, "pretrained_policy_checkpoint": args.policy_checkpoint,
        "iters": args.iters,
    }  # fmt: skip
    res = evaluate_and_write(
        agent=run.agent(policy_ck), policy_ck=policy_ck, tasks=run.tasks, args=args, extra=info, out_dir=out
    )
    curve.append(curve_point(args.iters, res))
    write_json(
        {"from_scratch": args.from_scratch, "curve": curve, "args": asdict(args)}, os.path.join(out, "curve.json")
    )


def main(args: Args) -> None:
    check_args(args)
    tasks = resolve_tasks(args.tasks)
    ensure_writable(args.output_dir, "runs")
    device, amp, gen = setup(args)
    skill_model, skill_ck = es.load_skill_model(args.skill_checkpoint, device)
    policy, policy_ck = tp.load_policy(args.policy_checkpoint, device)
    data = {t: expert_slice(d, args.expert_fraction) for t, d in load_datasets(args.data_dir, tasks).items()}
    check_inputs(args, tasks, skill_ck, policy_ck, data)
    sizes = ", ".join(f"{t} {d['rewards'].shape[0]} ep" for t, d in data.items())
    print(
        f"fine-tuning data: {sizes} (the last {args.expert_fraction:.0%} of each task's episodes in collection order)"
    )

    skill_args, policy_args = pretrained_args(args, skill_ck, policy_ck)
    mean, std = skill_model.obs_mean.cpu(), skill_model.obs_std.cpu()
    writer = make_writer(args, f"{args.exp_name}__{args.seed}__{int(time.time())}")
    skill_set_id = skill_ck["skill_set_id"]
    if args.from_scratch:  # the control: the same sizes, fresh weights, skills extracted on the held-out data
        skill_model, policy, mean, std = from_scratch(
            args=args, skill_ck=skill_ck, policy_ck=policy_ck, skill_args=skill_args, data=data, tasks=tasks,
            device=device, gen=gen, amp=amp, writer=writer,
        )  # fmt: skip
        skill_set_id = uuid.uuid4().hex  # a new skill set
    run = FineTuneRun(
        args=args, tasks=tasks, skill_model=skill_model, policy=policy, skill_args=skill_args,
        policy_args=policy_args, mean=mean, std=std, skill_set_id=skill_set_id,
        benchmark_seed=data[tasks[0]]["metadata"]["benchmark_seed"], fingerprint=data_fingerprint(data, "near-optimal"),
        gen=gen, device=device, writer=writer,
    )  # fmt: skip
    ep_data, index, dec_params, sampler = prepare_training(run, data, policy_ck)
    curve = finetune_side_by_side(
        run=run, ep_data=ep_data, index=index, dec_params=dec_params, sampler=sampler, gen=gen, amp=amp
    )
    write_outputs(run, curve)
    writer.close()


if __name__ == "__main__":
    cli(main, Args)
