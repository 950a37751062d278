"""Run machinery shared by the training stages and the baselines: not the algorithm.

- the optimiser every training stage uses (`make_optimizer`);
- each stage's argument checks, before any work (`check_skill_args`, `check_policy_args`);
- checkpoints: what every checkpoint of a skill run records (`SkillRun.checkpoint`), a policy checkpoint
  (`policy_checkpoint`; it names the module and class of its policy, `policy_source`, for
  train_policy.load_policy), and resuming either (`resume_skills`, `resume_policy`);
- a skill run's opening and end (`skill_output_paths`, `start_skill_run`, `finish_skill_run`);
- a policy run's opening and saving (`start_policy_run`, `checkpoint_saver`, `save_due`), shared with baselines/.
"""

from __future__ import annotations

import inspect
import os
import uuid
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from goskill_report import print_skill_table
from goskill_utils import (
    CKPT_VERSION,
    EPISODE_LEN,
    CheckpointError,
    EpisodeData,
    GoSkillError,
    compute_record,
    config_from_dict,
    data_fingerprint,
    ensure_writable,
    load_checkpoint,
    load_datasets,
    pooled_stats,
    require,
    require_counts,
    require_same_skill_set,
    restore_generator,
    save_atomic,
    setup,
    write_json,
)


def make_optimizer(model: nn.Module, args):
    """AdamW (lr, weight_decay) with a linear warm-up over args.warmup_steps; every training stage uses it."""
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / max(1, args.warmup_steps)))
    return opt, sched


def check_skill_args(args) -> None:
    """extract_skills.py's flags in range before any work: one line naming the flag, the value and what is allowed."""
    require_counts(
        ("--extract-iters", args.extract_iters),
        ("--n-layers", args.n_layers),
        ("--n-heads", args.n_heads),
        ("--d-model", args.d_model),
        ("--skill-dim", args.skill_dim),
        ("--encoder-hidden", args.encoder_hidden),
        ("--batch-per-task", args.batch_per_task),
        ("--log-every", args.log_every),
        ("--save-every", args.save_every),
    )
    require_counts(
        ("--enhance-iters", args.enhance_iters),
        ("--warmup-steps", args.warmup_steps),
        ("--reseed-every", args.reseed_every),
        ("--snapshot-every", args.snapshot_every),
        minimum=0,
    )
    require(args.continuous_skills or args.n_skills >= 2, "--n-skills", args.n_skills, "at least 2 skills")
    require(
        args.continuous_skills or 0 <= args.kmeans_init_step < args.extract_iters,
        "--kmeans-init-step",
        args.kmeans_init_step,
        f"a step inside extraction, 0..{args.extract_iters - 1} (--extract-iters "
        f"{args.extract_iters}), or the codebook is never fitted",
    )
    require(
        not args.positions_before_ln or args.decoder_positions == "token",
        "--positions-before-ln",
        True,
        f"--decoder-positions token (per-token positions), not {args.decoder_positions}",
    )
    require(
        args.warmup_steps < args.extract_iters,
        "--warmup-steps",
        args.warmup_steps,
        f"fewer than --extract-iters {args.extract_iters}",
    )
    require(args.lr > 0, "--lr", args.lr, "a learning rate > 0")
    require(0 <= args.dropout < 1, "--dropout", args.dropout, "a probability in [0, 1)")
    require(args.vq_alpha is None or args.vq_alpha >= 0, "--vq-alpha", args.vq_alpha, "a weight >= 0")
    require(0 < args.ema_decay < 1, "--ema-decay", args.ema_decay, "a decay in (0, 1)")
    require(args.grad_clip > 0, "--grad-clip", args.grad_clip, "a norm > 0")
    if args.action_encoder and not args.no_reached_goal:
        raise GoSkillError(
            "--action-encoder: the AE ablation has no goal encoder for reached-goal tokens "
            "(Table 1 row 4); add --no-reached-goal"
        )
    if args.multi_head and args.continuous_skills:
        raise GoSkillError("--multi-head: needs discrete skills (one head per code); drop --continuous-skills")
    if args.d_model % args.n_heads:
        raise GoSkillError(f"--d-model {args.d_model}: expected a multiple of --n-heads {args.n_heads}")
    if not 1 <= args.horizon < EPISODE_LEN:
        raise GoSkillError(f"--horizon {args.horizon}: expected 1..{EPISODE_LEN - 1}")


def check_policy_args(args) -> None:
    """train_policy.py's flags (and the baselines', which share them) in range before any work."""
    require_counts(
        ("--iters", args.iters),
        ("--batch-per-task", args.batch_per_task),
        ("--n-layers", args.n_layers),
        ("--n-heads", args.n_heads),
        ("--d-model", args.d_model),
        ("--context-len", args.context_len),
        ("--prompt-len", args.prompt_len),
        ("--prompt-top-episodes", args.prompt_top_episodes),
        ("--bc-hidden", args.bc_hidden),
        ("--bc-layers", args.bc_layers),
        ("--log-every", args.log_every),
        ("--save-every", args.save_every),
    )
    require_counts(("--warmup-steps", args.warmup_steps), ("--snapshot-every", args.snapshot_every), minimum=0)
    require(0 < args.top_fraction <= 1, "--top-fraction", args.top_fraction, "a fraction in (0, 1]")
    require(args.d_model % args.n_heads == 0, "--d-model", args.d_model, f"a multiple of --n-heads {args.n_heads}")
    require(args.warmup_steps < args.iters, "--warmup-steps", args.warmup_steps, f"fewer than --iters {args.iters}")
    require(args.lr > 0, "--lr", args.lr, "a learning rate > 0")
    require(0 <= args.dropout < 1, "--dropout", args.dropout, "a probability in [0, 1)")
    require(args.focal_gamma >= 0, "--focal-gamma", args.focal_gamma, "gamma >= 0 (Eq. 9)")
    require(args.return_scale > 0, "--return-scale", args.return_scale, "a scale > 0")
    require(args.grad_clip > 0, "--grad-clip", args.grad_clip, "a norm > 0")


@dataclass
class SkillRun:
    """What every checkpoint of one extract_skills.py run records besides the weights and optimiser state."""

    args: object  # extract_skills.Args
    tasks: list
    model_args: dict
    mean: torch.Tensor
    std: torch.Tensor
    benchmark_seed: int
    fingerprint: dict
    skill_set_id: str  # names this goal encoder + codebook; kept across --resume, checked by train_policy.py
    gen: torch.Generator
    stats: dict
    start: int = 0  # the iteration this invocation starts from (--resume); not in the checkpoints

    def checkpoint(self, model, step: int, stage: str, optimizer, scheduler=None) -> dict:
        return {
            "format_version": CKPT_VERSION,
            "kind": "skill_model",
            "stage": stage,
            "model_args": self.model_args,
            "model": model.state_dict(),
            "obs_mean": self.mean,
            "obs_std": self.std,
            "tasks": self.tasks,
            "benchmark_seed": self.benchmark_seed,
            "data_quality": self.args.data_quality,
            "args": asdict(self.args),
            "compute": compute_record(self.args),
            "skill_set_id": self.skill_set_id,
            "step": step,
            "optimizer": optimizer.state_dict(),
            "data_fingerprint": self.fingerprint,
            "scheduler": scheduler.state_dict() if scheduler else None,
            "generator": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "stats": self.stats,
        }


def resume_skills(path: str, model, model_args: dict, tasks: list, fingerprint: dict, opt, sched, gen, args):
    """--resume: load `skills_last.pt` into the model, optimiser, scheduler and RNGs after checking that it is
    this run's (model args, tasks, data) and that its step lies on this run's schedule (never rewound).
    -> (step, stats, checkpoint)."""
    ck = load_checkpoint(path, "skill_model")
    saved = asdict(config_from_dict(type(model).config_class, ck["model_args"], path))
    if saved != model_args or ck["tasks"] != tasks:
        diff = sorted(k for k in model_args if saved.get(k) != model_args[k]) or ["tasks"]
        raise CheckpointError(f"{path}: field 'model_args' differs from this run's args in {', '.join(diff)}")
    model.load_state_dict(ck["model"])
    if ck.get("data_fingerprint") != fingerprint:
        raise CheckpointError(
            f"{path}: field 'data_fingerprint': the checkpoint was trained on other data "
            f"(files, --tasks or --data-quality differ); resume with the same data"
        )
    total_iters = args.extract_iters + args.enhance_iters
    done_extract = ck["args"]["extract_iters"] if ck["stage"] == "enhance" else int(ck["step"])
    if (
        int(ck["step"]) > total_iters
        or (ck["stage"] == "enhance" and done_extract != args.extract_iters)
        or done_extract > args.extract_iters
    ):
        raise CheckpointError(
            f"{path}: field 'step': {ck['step']} ({ck['stage']}, after "
            f"{done_extract} extraction iterations) is past or off this run's schedule "
            f"(--extract-iters {args.extract_iters}, --enhance-iters {args.enhance_iters}); "
            f"a checkpoint is never rewound"
        )
    saved_opt = ck["args"].get("enhance_optimizer", "fresh")
    if ck["stage"] == "enhance" and saved_opt != args.enhance_optimizer:
        raise CheckpointError(
            f"{path}: field 'args.enhance_optimizer': expected {args.enhance_optimizer} (this run's), "
            f"found {saved_opt}; resume with the same --enhance-optimizer"
        )
    if ck["stage"] == "extract":  # an "enhance" checkpoint holds the decoder-only optimiser (run_enhancement)
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
    restore_generator(gen, ck["generator"], path)
    torch.set_rng_state(ck["torch_rng"])  # dropout's stream (CPU; see docs: bit-exact resume is a CPU guarantee)
    print(f"resumed from {path} at iteration {ck['step']}")
    return int(ck["step"]), ck.get("stats", {}), ck


def policy_source(model: nn.Module) -> dict:
    """Where a checkpoint's policy class lives: {"policy_module", "policy_class"}, which train_policy.policy_class
    imports. A baseline in its own file (baselines/, a fork's module) is found this way; the loader names none of
    them. A class of a file run as a script (`__main__`) is named by its path under the repository
    (baselines/harmodt.py -> baselines.harmodt)."""
    cls = type(model)
    module = cls.__module__
    if module == "__main__":
        rel = os.path.relpath(inspect.getfile(cls), os.path.dirname(os.path.abspath(__file__)))  # the repository
        module = rel.removesuffix(".py").replace(os.sep, ".")
    return {"policy_module": module, "policy_class": cls.__qualname__}


def policy_checkpoint(
    model,
    opt,
    sched,
    args,
    tasks,
    prompts,
    target_returns,
    mean,
    std,
    horizon,
    skill_ck,
    benchmark_seed,
    step,
    extra=None,
) -> dict:
    """prompts: `make_prompts` without target_return (every top episode's tail; evaluation draws one per episode)."""
    prompts_eval = {k: v.cpu() for k, v in prompts.items() if k != "target_return"}
    return {
        "format_version": CKPT_VERSION,
        "kind": "policy",
        "policy": args.policy,
        **policy_source(model),
        "model_args": asdict(model.cfg),
        "model": model.state_dict(),
        "tasks": tasks,
        "prompts": prompts_eval,
        "prompt_kind": "tail-of-top-episodes",
        "target_returns": {t: float(r) for t, r in zip(tasks, target_returns)},
        "return_scale": args.return_scale,
        "obs_mean": mean,
        "obs_std": std,
        "horizon": horizon,
        "benchmark_seed": benchmark_seed,
        "skill_set_id": skill_ck["skill_set_id"] if skill_ck else None,
        "data_quality": args.data_quality,
        "args": asdict(args),
        "compute": compute_record(args),
        "step": step,
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        **(extra or {}),
    }


def resume_policy(last: str, model, opt, sched, gen, args, tasks: list[str], skill_ck) -> int:
    """--resume: `policy_last.pt` into the model, optimiser, scheduler and RNGs, after checking that it is this
    run's (policy, sizes, tasks, skill set) and not past --iters. -> the step to continue from."""
    ck = load_checkpoint(last, "policy")
    saved = asdict(config_from_dict(type(model.cfg), ck["model_args"], last))
    if saved != asdict(model.cfg) or ck["tasks"] != tasks or ck["policy"] != args.policy:
        raise CheckpointError(f"{last}: field 'model_args': differs from this run's args (policy, sizes or tasks)")
    require_same_skill_set(ck, last, skill_ck["skill_set_id"] if skill_ck else None, args.skill_checkpoint)
    if int(ck["step"]) > args.iters:
        raise CheckpointError(
            f"{last}: field 'step': {ck['step']} is past --iters {args.iters}; resume with --iters >= {ck['step']}"
        )
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    restore_generator(gen, ck["generator"], last)
    torch.set_rng_state(ck["torch_rng"])  # dropout's stream
    print(f"resumed from {last} at iteration {ck['step']}")
    return int(ck["step"])


def start_policy_run(args) -> tuple[str, torch.device, object, torch.Generator]:
    """The opening of a policy run (this file's and the baselines'): `policy_last.pt` present if --resume, the
    output folders writable, then device, autocast and generator (goskill_utils.setup). -> (last, device, amp, gen)"""
    last = os.path.join(args.output_dir, "policy_last.pt")
    if args.resume and not os.path.exists(last):
        raise CheckpointError(f"{last}: --resume: checkpoint not found (drop --resume to start afresh)")
    if args.resume:  # a policy of another skill set is refused before any work (resume checks the rest)
        skill_set_id = None
        if args.policy == "go-skill":
            skill_set_id = load_checkpoint(args.skill_checkpoint, "skill_model")["skill_set_id"]
        require_same_skill_set(load_checkpoint(last, "policy"), last, skill_set_id, args.skill_checkpoint)
    ensure_writable(args.output_dir, "runs")
    return (last, *setup(args))


def checkpoint_saver(ckpt, last: str, args):
    """save(step) for train_loop: ckpt(step) to `last` (policy_last.pt), and to policy_<step>.pt at
    --snapshot-every."""

    def save(step: int) -> None:
        ck = ckpt(step)
        save_atomic(ck, last)
        if args.snapshot_every and step % args.snapshot_every == 0:
            save_atomic(ck, os.path.join(args.output_dir, f"policy_{step}.pt"))

    return save


def save_due(step: int, args) -> bool:
    """Whether iteration `step` (done) is saved: every --save-every and --snapshot-every, and the last."""
    snapshot = bool(args.snapshot_every) and step % args.snapshot_every == 0
    return step % args.save_every == 0 or snapshot or step == args.iters


def skill_output_paths(args) -> dict:
    """skills_extract.pt, skills.pt, skills_last.pt (keys "_extract", "", "_last"); --resume needs the last."""
    paths = {k: os.path.join(args.output_dir, f"skills{k}.pt") for k in ("_extract", "", "_last")}
    if args.resume and not os.path.exists(paths["_last"]):
        raise CheckpointError(f"{paths['_last']}: --resume: checkpoint not found (drop --resume to start afresh)")
    return paths


def start_skill_run(args, tasks: list[str], paths: dict, device, gen, build_model) -> tuple:
    """Data, model (`build_model(obs_dim)`) and optimiser of an extract_skills.py run, and with --resume the state
    they continue from. -> (SkillRun, model, EpisodeData, optimizer, scheduler, the resumed checkpoint or None)."""
    data_np = load_datasets(args.data_dir, tasks, args.data_quality)
    fingerprint = data_fingerprint(data_np, args.data_quality)
    mean, std, act_std = pooled_stats(data_np)
    data = EpisodeData(data_np, tasks, mean, std, device)
    model = build_model(data.obs.shape[-1]).to(device)
    model_args = asdict(model.cfg)
    model.set_normalization(mean, std, act_std)
    opt, sched = make_optimizer(model, args)
    start, stats, ck = 0, {}, None
    if args.resume:
        start, stats, ck = resume_skills(
            path=paths["_last"], model=model, model_args=model_args, tasks=tasks, fingerprint=fingerprint, opt=opt,
            sched=sched, gen=gen, args=args,
        )  # fmt: skip
    run = SkillRun(
        args=args, tasks=tasks, model_args=model_args, mean=mean, std=std,
        benchmark_seed=data_np[tasks[0]]["metadata"]["benchmark_seed"], fingerprint=fingerprint,
        skill_set_id=ck["skill_set_id"] if start else uuid.uuid4().hex, gen=gen, stats=stats, start=start,
    )  # fmt: skip
    n_params = sum(p.numel() for p in model.parameters())
    print(f"skill model: {n_params / 1e6:.2f}M parameters, {len(tasks)} tasks, {len(data.obs)} episodes")
    return run, model, data, opt, sched, ck


def finish_skill_run(run: SkillRun, model, mse: dict, paths: dict, opts: tuple) -> None:
    """The per-skill error after enhancement (`mse`) into the stats, then the final checkpoint `skills.pt` (also
    `skills_last.pt`) and `skill_stats.json`. opts: (enhancement optimiser, extraction optimiser, its scheduler)."""
    run.stats["mse_per_skill_after_enhancement"] = {str(k): v for k, v in mse.items()}
    args, (opt_e, opt, sched) = run.args, opts
    total = args.extract_iters + args.enhance_iters
    if args.enhance_iters:
        final = run.checkpoint(model, total, "enhance", opt_e)
    else:
        final = run.checkpoint(model, total, "extract", opt, sched)
    save_atomic(final, paths[""])
    save_atomic(final, paths["_last"])
    write_json(run.stats, os.path.join(args.output_dir, "skill_stats.json"))
    print_skill_table(run.stats)
    print(f"wrote {paths['']}")
