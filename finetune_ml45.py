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
import train_policy as tp
from collect_sac import resolve_tasks
from evaluate import SeqAgent, evaluate_and_write, run_episodes, summarize
from goskill_utils import (
    EPISODE_LEN,
    CheckpointError,
    GoSkillError,
    cli,
    ensure_writable,
    load_datasets,
    make_writer,
    require,
    require_counts,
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


def check_inputs(args: Args, tasks: list[str], sck: dict, pck: dict, data: dict) -> None:
    """The two pre-trained checkpoints and the held-out data fit together, or one line says what does not."""
    if pck["policy"] != "go-skill":
        raise CheckpointError(
            f"{args.policy_checkpoint}: field 'policy': expected 'go-skill', found "
            f"{pck['policy']!r} (this stage fine-tunes the skill decoder and the skill policy)"
        )
    if pck["skill_set_id"] != sck["skill_set_id"]:
        raise CheckpointError(
            f"{args.policy_checkpoint}: field 'skill_set_id': expected {sck['skill_set_id']} "
            f"(the skills of {args.skill_checkpoint}), found {pck['skill_set_id']}"
        )
    overlap = sorted(set(tasks) & (set(sck["tasks"]) | set(pck["tasks"])))
    if overlap:
        msg = f"{args.policy_checkpoint}: field 'tasks': held-out task(s) {', '.join(overlap)} were in pre-training"
        if not args.allow_pretrain_overlap:
            raise GoSkillError(msg + " (pass --allow-pretrain-overlap to fine-tune anyway)")
        print(f"warning: {msg}")
    obs_dim = data[tasks[0]]["observations"].shape[-1]
    if sck["model_args"]["obs_dim"] != obs_dim:
        raise CheckpointError(
            f"{args.skill_checkpoint}: field 'model_args.obs_dim': expected {obs_dim} "
            f"(the data), found {sck['model_args']['obs_dim']}"
        )


def curve_point(step: int, res: dict) -> dict:
    """One entry of curve.json: the evaluation after `step` fine-tuning iterations."""
    keys = ("mean_success_rate", "mean_return", "tasks")
    return {"iteration": step, **{k: res[k] for k in keys}}


def pretrained_args(args: Args, sck: dict, pck: dict):
    """The pre-trained runs' own args (sizes, loss settings, the policy's batch) with this run's lr, seed, data."""
    this_run = dict(lr=args.lr, seed=args.seed, tasks=args.tasks, data_dir=args.data_dir, data_quality="near-optimal")
    sargs = dataclasses.replace(es.Args(**sck["args"]), **this_run)
    pargs = dataclasses.replace(
        tp.Args(**pck["args"]),
        **this_run,
        warmup_steps=args.warmup_steps,
        batch_per_task=args.batch_per_task or pck["args"]["batch_per_task"],
    )
    return sargs, pargs


def from_scratch(args: Args, sck: dict, pck: dict, sargs, data: dict, tasks: list[str], device, gen, amp, writer):
    """--from-scratch: fresh models of the pre-trained sizes, normalised on the held-out data, and skills extracted
    there for --scratch-extract-iters (default 30 % of --iters). -> (skill model, policy, obs mean, obs std)."""
    torch.manual_seed(args.seed)
    skill_model = es.SkillModel(**sck["model_args"]).to(device)
    mean, std, act_std = es.pooled_stats(data)
    skill_model.set_normalization(mean, std, act_std)
    policy = tp.SeqPolicy(**pck["model_args"]).to(device)
    n_ex = args.scratch_extract_iters if args.scratch_extract_iters is not None else int(0.3 * args.iters)
    xargs = dataclasses.replace(
        sargs,
        extract_iters=n_ex,
        kmeans_init_step=min(sargs.kmeans_init_step, n_ex // 3),
        reseed_every=min(sargs.reseed_every, max(1, n_ex // 5)),
        warmup_steps=args.warmup_steps,
        save_every=10**9,
    )
    ep_data = es.EpisodeData(data, tasks, mean, std, device)
    opt, sched = es.make_optimizer(skill_model, xargs)  # xargs: this run's lr and warm-up
    es.run_extraction(skill_model, ep_data, xargs, opt, sched, gen, amp, writer)
    print(f"from scratch: extracted skills on the held-out tasks for {n_ex} iterations")
    return skill_model, policy, mean, std


def main(args: Args) -> None:
    check_args(args)
    tasks = resolve_tasks(args.tasks)
    ensure_writable(args.output_dir, "runs")
    device, amp, gen = setup(args)
    skill_model, sck = es.load_skill_model(args.skill_checkpoint, device)
    policy, pck = tp.load_policy(args.policy_checkpoint, device)
    data = {t: expert_slice(d, args.expert_fraction) for t, d in load_datasets(args.data_dir, tasks).items()}
    check_inputs(args, tasks, sck, pck, data)
    benchmark_seed = data[tasks[0]]["metadata"]["benchmark_seed"]
    sizes = ", ".join(f"{t} {d['rewards'].shape[0]} ep" for t, d in data.items())
    print(
        f"fine-tuning data: {sizes} (the last {args.expert_fraction:.0%} of each task's episodes in collection order)"
    )

    sargs, pargs = pretrained_args(args, sck, pck)
    mean, std = skill_model.obs_mean.cpu(), skill_model.obs_std.cpu()
    writer = make_writer(args, f"{args.exp_name}__{args.seed}__{int(time.time())}")
    skill_set_id = sck["skill_set_id"]
    if args.from_scratch:  # the control: the same sizes, fresh weights, skills extracted on the held-out data
        skill_model, policy, mean, std = from_scratch(args, sck, pck, sargs, data, tasks, device, gen, amp, writer)
        skill_set_id = uuid.uuid4().hex  # a new skill set

    # frozen encoder + codebook: label every window for enhancement, every decision point for the policy
    ep_data = es.EpisodeData(data, tasks, mean, std, device)
    H = skill_model.H
    starts = torch.arange(0, EPISODE_LEN - H + 1)
    labels, _ = es.label_skills(skill_model, ep_data.obs, ep_data.act, starts, normalized=True)
    index = tuple(x.to(device) for x in es.build_skill_index(labels, starts))
    print(f"skills in the held-out data: {dict(zip(index[2].tolist(), index[3].tolist()))}")
    dec_params = es.freeze_encoder_and_codebook(skill_model)
    opt_d = torch.optim.AdamW(dec_params, lr=args.lr, weight_decay=sargs.weight_decay)
    seqs = {t: tp.build_sequences(pck["policy"], data[t], skill_model, mean, std, pargs.return_scale, H) for t in tasks}
    token_table = tp.token_table_of(skill_model)
    prompts = tp.make_prompts(seqs, pargs.prompt_len, pargs.prompt_top_episodes, token_table)
    sampler = tp.SequenceSampler(seqs, prompts, pargs.context_len, pargs.augment, device, token_table)
    opt_p, sched_p = es.make_optimizer(policy, pargs)
    dec_batch = len(tasks) * 2 * pargs.batch_per_task

    def policy_ck(step):
        return tp.policy_checkpoint(
            policy,
            opt_p,
            sched_p,
            pargs,
            tasks,
            prompts,
            prompts["target_return"],
            mean,
            std,
            H,
            {"skill_set_id": skill_set_id},
            benchmark_seed,
            step,
            {"finetune_args": asdict(args), "pretrained_policy": args.policy_checkpoint},
        )

    def skill_ck(step):
        return {
            **sck,
            "model_args": skill_model.cfg,
            "model": skill_model.state_dict(),
            "obs_mean": mean,
            "obs_std": std,
            "tasks": tasks,
            "benchmark_seed": benchmark_seed,
            "stage": "enhance",
            "skill_set_id": skill_set_id,
            "args": asdict(sargs),
            "data_quality": "near-optimal",
            "step": step,
            "optimizer": opt_d.state_dict(),
            "finetune_args": asdict(args),
            "pretrained_skills": args.skill_checkpoint,
        }

    def evaluate_now(step):
        agent = SeqAgent(policy.eval(), policy_ck(step), skill_model.eval(), None, device, args.seed)
        res = summarize(
            run_episodes(
                agent, tasks, args.episodes_per_task, benchmark_seed, args.envs_per_task, args.seed, goals=args.goals
            )["tasks"]
        )
        policy.train(), skill_model.train()
        writer.add_scalar("eval/mean_success_rate", res["mean_success_rate"], step)
        writer.add_scalar("eval/mean_return", res["mean_return"], step)
        print(f"iteration {step}: success {res['mean_success_rate']:.3f} return {res['mean_return']:.1f}")
        return curve_point(step, res)

    # side by side (Sec. 3.4): one decoder step with per-skill resampling + one policy step per iteration
    curve, t0 = [evaluate_now(0)], time.time()
    skill_model.train(), policy.train()
    for it in range(1, args.iters + 1):
        mse = es.enhancement_step(skill_model, opt_d, dec_params, ep_data, index, dec_batch, sargs, gen, amp)
        loss = tp.policy_step(policy, opt_p, sched_p, sampler, pargs, gen, amp)[0]
        if it % 50 == 0 or it == 1:
            writer.add_scalar("losses/decoder_action_mse", mse.item(), it)
            writer.add_scalar("losses/policy_loss", loss.item(), it)
        if it % args.eval_every == 0 and it < args.iters:
            curve.append(evaluate_now(it))
    el = time.time() - t0
    print(f"fine-tuning: {args.iters} iterations in {el:.0f}s ({el / max(1, args.iters):.3f} s/iteration)")

    os.makedirs(args.output_dir, exist_ok=True)
    save_atomic(skill_ck(args.iters), os.path.join(args.output_dir, "skills.pt"))
    save_atomic(policy_ck(args.iters), os.path.join(args.output_dir, "policy.pt"))
    agent = SeqAgent(policy.eval(), policy_ck(args.iters), skill_model.eval(), None, device, args.seed)
    res = evaluate_and_write(
        agent,
        policy_ck(args.iters),
        tasks,
        args,
        {
            "skill_checkpoint": os.path.join(args.output_dir, "skills.pt"),
            "policy_checkpoint": os.path.join(args.output_dir, "policy.pt"),
            "from_scratch": args.from_scratch,
            "pretrained_skill_checkpoint": args.skill_checkpoint,
            "pretrained_policy_checkpoint": args.policy_checkpoint,
            "iters": args.iters,
        },
        args.output_dir,
    )
    curve.append(curve_point(args.iters, res))
    write_json(
        {"from_scratch": args.from_scratch, "curve": curve, "args": asdict(args)},
        os.path.join(args.output_dir, "curve.json"),
    )
    writer.close()


if __name__ == "__main__":
    cli(main, Args)
