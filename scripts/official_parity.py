"""Parity run: the authors' own GO-Skill code (DarkDawn233/GoSkill) trained on this project's data and
evaluated by this project's evaluation, so the two implementations can be compared on equal terms.

The authors' code is not part of this repository: `--official-dir` is a local checkout of it, put on
`sys.path` at run time (never vendored, never fetched). What the authors' code needs on top of
requirements.txt: `pip install -r scripts/requirements-official.txt`. The data conversion functions
(`to_official_trajectories`, `from_official_trajectories`, `official_prompt_ids`, `official_prompts`) are
pure numpy and import nothing of theirs, so tests/test_official_parity.py runs without their code.

What it does, in main_skill_dt.py's order (driving their classes; main_skill_dt.py itself is not run):

    their set_seed(seed); this project's <data-dir>/<task>.npz -> their per-episode dicts + prompt lists
    (+ 'rtgs' by their discount_cumsum, as load_data_prompt does); per-task info by their get_task_info;
    pooled state mean/std (their process_total_data_mean); their process_info
    SkillQuantizedTransformer + SkillQuantizedTrainer, SkillPromptDecisionTransformer + SkillPromptSequenceTrainer,
    their batch functions (get_prompt_batch_fn)
    --extract-iters x skill_quantized_trainer.pure_train_iteration_mix()            (skill extraction)
    skill_quantized_trainer.preprocess_skills(...)                                  (label every step)
    skill_quantized_trainer.get_prompt_batch_fn(..., resample=True, skill_index_in_data=...)
    --policy-iters x [skill_dt_trainer.pure_train_iteration_mix(skill_model),
                      skill_quantized_trainer.pure_train_iteration_mix(only_train_decode=True)]
    evaluation: OfficialAgent (their skill_dt_evaluate_episode_rtg, step by step) run by evaluate.run_episodes

Writes <output-dir>/results.{json,md} in evaluate.py's schema (`"policy": "official-go-skill"`; accepted by
`scripts/report.py --aggregate` and `--plot`), skill_usage_eval.{json,png}, their config.json (the variant, as
main_skill_dt.py saves it) and both models' state dicts by their save_model; with `--eval-prompt both` the
per-episode rule's results.{json,md} and skill usage in <output-dir>/per-episode as well.

Adaptations of their code (everything that differs from `python main_skill_dt.py --alg_name=skill_dt
--env_name=metaworld with ...`); nothing in --official-dir is modified:
 1. Orchestration: main_skill_dt.py's experiment_mix_env is replicated here (order above), not run. Left
    out: wandb (log_to_wandb=False); get_server_name(), which opens a UDP socket to a public address to
    name the run; the evaluation at the first and every train_eval_interval-th interleaved iteration
    (it draws prompts from numpy's global RNG, so the batches after it differ from main_skill_dt.py's at
    the same seed); the intermediate checkpoints (only the final models are saved); few-shot.
 2. Data: this project's datasets, loaded and validated by goskill_utils.load_datasets as the stages do,
    converted in memory (`to_official_trajectories`), instead of their hard-coded DATA_PATH
    `/data1/metaworld/<task>/<i>.npz` (MTDiff's data). Their data_mode 'expert' (2000 episodes) =
    --data-quality near-optimal (every episode), 'medium' (the first 1000) = sub-optimal (the first half).
 3. Prompt sets: their others/get_prompt.py writes, per task and mode, the 4 episodes of highest return
    (hard-coded ids of the MTDiff data, found by its check_data(): all 2000 episodes for 'expert', the first
    1000 for 'medium') to prompt/<task>-prompt-<mode>.npy; here the same rule is applied to the loaded split
    (`official_prompt_ids`, --prompt-top-episodes 4) and the copies are kept in memory (`official_prompts`).
 4. Tasks: any list of MetaWorld v3 tasks (--tasks) instead of config/env/metaworld/<env>.json (the release
    has mt30, mt50 and ml45 but not the mt10.json that main_skill_dt.py refers to); variant['env'] is
    'metaworld-custom' (their code only tests for 'metaworld' in it).
 5. Env info: state and action sizes (39, 4) come from the data, not from a constructed env; the per-task
    loop of their get_task_env_and_info is replicated around their get_task_info (max_ep_len 500,
    scale 1000, target return = the best prompt return).
 6. Config: their config/default.json, config/env/metaworld.json and config/alg/skill_dt.json are read by
    their params.py; the command line below overrides model sizes, iteration counts, batch sizes, warm-up,
    learning rate etc. (both models get the same --n-layers/--d-model/--n-heads); every value that differs
    from their config is printed and recorded in results.json ('official_overrides'). device='cpu'.
 7. Stubs, set in sys.modules before their code is imported: MTDT.envs.vec_env (gym's AsyncVectorEnv) and
    MTDT.envs.wrappers (gym.Wrapper). They need gym 0.23 and MetaWorld v2 on mujoco-py, which no longer
    install; nothing of them is used (the evaluation below replaces their vector env). No other patch.
 8. Evaluation: their skill_dt_evaluate_episode_rtg, re-expressed as an agent (`OfficialAgent`, calling their
    get_skill, get_action and vq_codes_to_encodes; the prompt from their get_all_prompt), stepped by this
    project's evaluate.run_episodes on MetaWorld v3 (same envs, fresh random positions and seeds as
    `evaluate.py --seed`, success recorded) instead of their VecEnv over MetaWorld v2 processes seeded by
    env.seed(seed). As in their eval_iteration_multienv, one prompt is drawn per task per evaluation (numpy's
    global RNG, after training) and shared by all that task's episodes (`--eval-prompt per-task`, the default;
    per-episode draws one per episode; both evaluates the one training under each rule).
 9. Versions: transformers 4.37.2, einops 0.8.0, einx 0.3.0, json5 0.9.25 as their requirements.txt; torch
    2.13 and numpy 2.4 (theirs: torch 2.3.1, numpy 1.26.4) run it unpatched; their torch.cuda.amp.autocast
    FutureWarnings are silenced. Threads: torch.set_num_threads(OMP_NUM_THREADS or all cores).
10. A check their code lacks: --skill-batch-size x tasks >= --n-codes, else their get_batch_for_skill draws
    0 windows per skill and stops in torch.cat (a one-line error here instead).

Run:  python scripts/official_parity.py --official-dir ../official --data-dir data --tasks mt10 \\
          --n-layers 2 --d-model 128 --n-heads 4 --extract-iters 600 --policy-iters 1400 --warmup-steps 200
"""

from __future__ import annotations

import itertools
import json
import os
import random
import sys
import time
import types
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from evaluate import evaluate_and_write  # noqa: E402
from goskill_env import resolve_tasks  # noqa: E402
from goskill_utils import (  # noqa: E402
    EPISODE_LEN,
    GoSkillError,
    cli,
    compute_record,
    ensure_writable,
    load_datasets,
    require,
    require_counts,
)
from goskill_utils import progress as show_progress  # noqa: E402

METHOD = "official-go-skill"  # results.json's "policy" and "method": plots and tables tell it apart
OFFICIAL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")  # their episode dicts
DATA_MODE = {"near-optimal": "expert", "sub-optimal": "medium"}  # this project's split -> their data_mode


@dataclass
class Args:
    official_dir: str
    """a local checkout of the authors' code (github DarkDawn233/GoSkill: main_skill_dt.py, MTDT/, config/)"""
    data_dir: str = "data"
    """this project's datasets, <data-dir>/<task>.npz (collect_sac.py)"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train) or a comma list of task names"""
    data_quality: Literal["near-optimal", "sub-optimal"] = "near-optimal"
    """near-optimal (every episode; their 'expert') or sub-optimal (the first half; their 'medium')"""
    seed: int = 1
    """their set_seed(seed) for training (their default.json: 1), and evaluate.py --seed for the evaluation"""
    n_layers: int = 6
    """transformer layers of the skill decoder and of the skill policy (their config: 6)"""
    d_model: int = 256
    """width of both transformers and of the goal encoder (their config: 256)"""
    n_heads: int = 8
    """attention heads of both transformers (their config: 8)"""
    dropout: float = 0.1
    """residual and attention dropout of both transformers (their config: 0.1)"""
    horizon: int = 10
    """skill length H: env steps per skill (their config: skill_length 10)"""
    n_codes: int = 16
    """skills in the codebook (their config: n_codebook 16)"""
    code_dim: int = 64
    """dimension of a skill code (their config: vq_size 64)"""
    extract_iters: int = 30000
    """skill-extraction iterations (their config: skill_quantized_model.max_iters 30000)"""
    policy_iters: int = 70000
    """interleaved iterations, each one policy step + one decoder-only step (their config: skill_dt_model.max_iters)"""
    context_len: int = 20
    """skill decisions in the policy's history (their config: max_length 20)"""
    prompt_len: int = 10
    """skill decisions in the prompt (their config: prompt_length 10)"""
    prompt_episodes: int = 1
    """prompt episodes per sequence (their config: prompt_episode 1)"""
    prompt_top_episodes: int = 4
    """the prompt set: this many highest-return episodes per task (their others/get_prompt.py: 4)"""
    eval_prompt: Literal["per-task", "per-episode", "both"] = "per-task"
    """per-task: one prompt per task drawn from the prompt set, shared by all of that task's evaluation episodes
    (their eval_iteration_multienv); per-episode: a fresh draw for every episode (evaluate.py's default rule);
    both: the one training evaluated under each rule on the same positions, per-episode into
    <output-dir>/per-episode, then per-task into <output-dir>, each from the random state training left"""
    skill_batch_size: int = 16
    """skill-model windows per task per iteration (their config: 16)"""
    policy_batch_size: int = 8
    """policy sequences per task per iteration (their config: 8)"""
    lr: float = 3e-4
    """AdamW learning rate of both models (their config: 3e-4)"""
    weight_decay: float = 1e-4
    """AdamW weight decay of both models (their config: 1e-4)"""
    warmup_steps: int = 5000
    """linear learning-rate warm-up of both models, in iterations (their config: 5000)"""
    episodes_per_task: int = 50
    """evaluation: full 500-step episodes per task, each on a fresh random position (as evaluate.py)"""
    envs_per_task: int = 10
    """evaluation: env instances per task stepped together (as evaluate.py)"""
    goals: Literal["random", "fixed"] = "random"
    """evaluation positions, as evaluate.py --goals"""
    log_every: int = 100
    """print the losses every this many iterations"""
    output_dir: str = "results/official-go-skill"
    """folder for results.{json,md}, skill_usage_eval.*, config.json and the two models"""


# ----------------------------------------------------------------------------------------------
# Data conversion (pure numpy: nothing of the authors' code is imported here)
# ----------------------------------------------------------------------------------------------
def to_official_trajectories(d: dict) -> list[dict]:
    """One task's dataset as load_task_dataset returns it (observations [N, T+1, S] = s_0..s_T, actions,
    rewards, terminals [N, T]) -> the authors' per-episode dicts (MTDiff's `<i>.npz` files): observations
    s_0..s_{T-1}, actions, rewards, next_observations s_1..s_T, terminals, each [T, ...]. The arrays are
    views of the dataset's (their training code only reads them; it adds keys to the dicts)."""
    obs = d["observations"]
    return [
        {
            "observations": obs[i, :-1],
            "actions": d["actions"][i],
            "rewards": d["rewards"][i],
            "next_observations": obs[i, 1:],
            "terminals": d["terminals"][i],
        }
        for i in range(obs.shape[0])
    ]


def from_official_trajectories(trajectories: list[dict]) -> dict:
    """The inverse of `to_official_trajectories`: the authors' per-episode dicts -> this project's arrays
    (observations [N, T+1, S], actions, rewards, terminals, and timeouts: MetaWorld's truncation at the last
    step). Every episode must be one chain of states: next_observations[t] == observations[t + 1]."""
    for i, tr in enumerate(trajectories):
        if set(OFFICIAL_KEYS) - set(tr):
            raise GoSkillError(f"episode {i}: keys {sorted(set(OFFICIAL_KEYS) - set(tr))}: missing")
        if not np.array_equal(tr["next_observations"][:-1], tr["observations"][1:]):
            raise GoSkillError(f"episode {i}: next_observations[t] != observations[t + 1] (not one episode)")
    obs = np.stack([np.concatenate([tr["observations"], tr["next_observations"][-1:]]) for tr in trajectories])
    out = {"observations": obs.astype(np.float32)}
    for key, dtype in (("actions", np.float32), ("rewards", np.float32), ("terminals", np.bool_)):
        out[key] = np.stack([tr[key] for tr in trajectories]).astype(dtype)
    out["timeouts"] = np.zeros_like(out["terminals"])
    out["timeouts"][:, -1] = True
    return out


def official_prompt_ids(trajectories: list[dict], n: int = 4) -> list[int]:
    """Which episodes form the authors' prompt set: their others/get_prompt.py hard-codes the ids that its
    check_data() prints, the n = 4 episodes of highest return (`sorted(..., reverse=True)`: highest first,
    ties in episode order), among all episodes for 'expert' and the first 1000 for 'medium' (= the
    loaded split here)."""
    returns = [(i, np.sum(tr["rewards"])) for i, tr in enumerate(trajectories)]
    return [i for i, _ in sorted(returns, key=lambda x: x[1], reverse=True)[:n]]


def official_prompts(trajectories: list[dict], n: int = 4) -> list[dict]:
    """The authors' prompt trajectories of one task: copies of the `official_prompt_ids` episodes, in that
    order (get_prompt.py saves them to their own .npy file, so they are separate from the training episodes:
    preprocess_skills labels them separately)."""
    return [{k: np.array(v) for k, v in trajectories[i].items()} for i in official_prompt_ids(trajectories, n)]


# ----------------------------------------------------------------------------------------------
# The authors' code: import (lazy), configuration, training
# ----------------------------------------------------------------------------------------------
class _NotAvailable:
    """Placeholder for their gym-based classes (SeedWrapper, VecEnv): never used here."""

    def __init__(self, *args, **kwargs):
        raise GoSkillError("the authors' gym/MetaWorld-v2 env code is not available in official_parity.py")


def import_official(official_dir: str) -> types.SimpleNamespace:
    """Their modules, imported from --official-dir (appended to sys.path), with the two gym modules stubbed."""
    root = Path(official_dir)
    for rel in ("main_skill_dt.py", "MTDT/model/skill_quantized_model.py", "config/alg/skill_dt.json"):
        if not (root / rel).is_file():
            raise GoSkillError(f"--official-dir {official_dir}: {rel} not found (expected a GoSkill checkout)")
    if str(root.resolve()) not in sys.path:
        sys.path.append(str(root.resolve()))
    for name, attr in (("MTDT.envs.vec_env", "VecEnv"), ("MTDT.envs.wrappers", "SeedWrapper")):
        stub = types.ModuleType(name)
        setattr(stub, attr, _NotAvailable)
        sys.modules[name] = stub
    warnings.filterwarnings("ignore", message=r".*torch\.cuda\.amp\.autocast", category=FutureWarning)
    try:
        from MTDT.envs.construct_envs import get_task_info
        from MTDT.model.skill_prompt_dt import SkillPromptDecisionTransformer
        from MTDT.model.skill_quantized_model import SkillQuantizedTransformer
        from MTDT.trainer.skill_prompt_trainer import SkillPromptSequenceTrainer
        from MTDT.trainer.skill_quantized_trainer import SkillQuantizedTrainer
        from MTDT.utils.others import discount_cumsum, set_seed
        from MTDT.utils.params import get_args, get_default_args, recursive_dict_update
        from MTDT.utils.process_data import process_info, process_total_data_mean
        from MTDT.utils.prompt_fns import get_all_prompt
    except ImportError as e:
        raise GoSkillError(
            f"--official-dir {official_dir}: their code does not import ({type(e).__name__}: {e}); "
            f"install its requirements: pip install -r scripts/requirements-official.txt"
        ) from None
    return types.SimpleNamespace(
        get_task_info=get_task_info,
        SkillPromptDecisionTransformer=SkillPromptDecisionTransformer,
        SkillQuantizedTransformer=SkillQuantizedTransformer,
        SkillPromptSequenceTrainer=SkillPromptSequenceTrainer,
        SkillQuantizedTrainer=SkillQuantizedTrainer,
        discount_cumsum=discount_cumsum,
        set_seed=set_seed,
        get_args=get_args,
        get_default_args=get_default_args,
        recursive_dict_update=recursive_dict_update,
        process_info=process_info,
        process_total_data_mean=process_total_data_mean,
        get_all_prompt=get_all_prompt,
    )


def official_variant(off, args: Args, data_mode: str) -> tuple[dict, list]:
    """Their configuration (default.json + env/metaworld.json + alg/skill_dt.json, read by their params.py),
    with this run's command-line values; returns (variant, [(key, their value, used value) that differ])."""
    variant = off.get_default_args()
    variant = off.recursive_dict_update(variant, off.get_args(["", "--env_name=metaworld"], "--env_name", "env"))
    variant = off.recursive_dict_update(variant, off.get_args(["", "--alg_name=skill_dt"], "--alg_name", "alg"))
    model = dict(
        n_layer=args.n_layers,
        hidden_size=args.d_model,
        n_head=args.n_heads,
        resid_pdrop=args.dropout,
        attn_pdrop=args.dropout,
        learning_rate=args.lr,
        weight_decay=args.weight_decay,
        warmup_steps=args.warmup_steps,
    )
    want = {
        "seed": args.seed,
        "device": "cpu",
        "log_to_wandb": False,
        "env": "metaworld-custom",
        "data_mode": data_mode,
        "num_eval_episodes": args.episodes_per_task,
        "skill_length": args.horizon,
        "skill_quantized_model": {
            **model,
            "n_codebook": args.n_codes,
            "vq_size": args.code_dim,
            "batch_size": args.skill_batch_size,
            "max_iters": args.extract_iters,
        },
        "skill_dt_model": {
            **model,
            "batch_size": args.policy_batch_size,
            "max_iters": args.policy_iters,
            "max_length": args.context_len,
            "prompt_length": args.prompt_len,
            "prompt_episode": args.prompt_episodes,
        },
    }
    changed = []
    for key, value in want.items():
        items = value.items() if isinstance(value, dict) else [(None, value)]
        for sub, v in items:
            old = variant[key][sub] if sub else variant.get(key)
            if old != v:
                changed.append((f"{key}.{sub}" if sub else key, old, v))
            if sub:
                variant[key][sub] = v
            else:
                variant[key] = v
    return variant, changed


def train_official(off, args: Args, data: dict, tasks: list[str], variant: dict) -> dict:
    """main_skill_dt.py's training, in its order, with their classes, trainers and batch functions."""
    off.set_seed(variant["seed"])
    device = variant["device"]
    # load_data_prompt: the episodes and the prompt episodes, each with 'rtgs' (preprocess_rtg)
    trajectories_list = [to_official_trajectories(data[t]) for t in tasks]
    prompt_trajectories_list = [official_prompts(tr, args.prompt_top_episodes) for tr in trajectories_list]
    if variant["preprocess_rtg"]:
        for episode in itertools.chain(*trajectories_list, *prompt_trajectories_list):
            episode["rtgs"] = off.discount_cumsum(episode["rewards"], gamma=1.0)
    # get_task_env_and_info without the envs
    train_info = {}
    for i, task in enumerate(tasks):
        max_ep_len, env_targets, scale = off.get_task_info(
            variant["env"], task, trajectories_list[i], prompt_trajectories_list[i]
        )
        train_info[task] = dict(
            task_idx=i,
            max_ep_len=max_ep_len,
            env_targets=env_targets,
            scale=scale,
            state_dim=variant["state_dim"][0],
            act_dim=variant["act_dim"][0],
            device=device,
        )
    if variant["average_state_mean"]:
        mean, std = off.process_total_data_mean(list(itertools.chain.from_iterable(trajectories_list)), "normal")
        variant["total_state_mean"], variant["total_state_std"] = mean, std
    train_info = off.process_info(
        tasks,
        trajectories_list,
        train_info,
        variant.get("mode", "normal"),
        variant["data_mode"],
        variant["pct_traj"],
        variant,
    )

    sq_config, dt_config = variant["skill_quantized_model"], variant["skill_dt_model"]
    skill_model = off.SkillQuantizedTransformer(
        src_state_dim=variant["src_state_dim"],
        state_dim=variant["state_dim"],
        act_dim=variant["act_dim"],
        skill_length=variant["skill_length"],
        config=sq_config,
    ).to(device=device)
    sq_trainer = off.SkillQuantizedTrainer(model=skill_model, config=sq_config)
    sq_trainer.get_prompt_batch_fn(
        trajectories_list, None, train_info, tasks, variant["no_state_normalize"], resample=False
    )
    policy = off.SkillPromptDecisionTransformer(
        state_dim=variant["state_dim"],
        act_dim=variant["act_dim"],
        skill_length=skill_model.skill_length,
        vq_size=skill_model.vq_size,
        n_codebook=skill_model.n_codebook,
        config=dt_config,
        no_rtg=variant["no_rtg"],
    ).to(device=device)
    dt_trainer = off.SkillPromptSequenceTrainer(model=policy, config=dt_config)
    dt_trainer.get_prompt_batch_fn(
        trajectories_list, prompt_trajectories_list, train_info, tasks, variant["no_state_normalize"]
    )
    n_params = {k: sum(p.numel() for p in m.parameters()) for k, m in (("skill", skill_model), ("policy", policy))}
    print(f"official models: skill model {n_params['skill']:,} parameters, skill policy {n_params['policy']:,}")

    timing = {}
    bar = show_progress(total=sq_config["max_iters"], desc="official extraction")
    t0 = time.time()
    for it in range(sq_config["max_iters"]):
        out = sq_trainer.pure_train_iteration_mix()
        bar.update(1)
        if (it + 1) % args.log_every == 0 or it == 0:
            print(
                f"extraction {it + 1}: loss {out['skill_quantized_training/train_loss_mean']:.4f} "
                f"(action {out['skill_quantized_training/loss_mean']:.4f}, "
                f"vq {out['skill_quantized_training/vq_loss_mean']:.4f})",
                flush=True,
            )
    bar.close()
    timing["extraction_s_per_iter"] = (time.time() - t0) / max(1, sq_config["max_iters"])

    t0 = time.time()
    skill_index_in_data = None
    if dt_config["preprocess_skill"]:
        trajectories_list, prompt_trajectories_list, skill_index_in_data = sq_trainer.preprocess_skills(
            trajectories_list=trajectories_list,
            prompt_trajectories_list=prompt_trajectories_list,
            task_name_list=tasks,
            task_info_dict=train_info,
            no_state_normalize=variant["no_state_normalize"],
            preprocess_traj_num=variant["preprocess_traj_num"],
        )
    timing["labelling_s"] = time.time() - t0
    if sq_config["resample"]:
        sq_trainer.get_prompt_batch_fn(
            trajectories_list,
            None,
            train_info,
            tasks,
            variant["no_state_normalize"],
            resample=True,
            skill_index_in_data=skill_index_in_data,
        )

    bar = show_progress(total=dt_config["max_iters"], desc="official policy + decoder")
    t0 = time.time()
    for it in range(dt_config["max_iters"]):
        out = dt_trainer.pure_train_iteration_mix(skill_model=skill_model)
        out.update(sq_trainer.pure_train_iteration_mix(only_train_decode=True))
        bar.update(1)
        if (it + 1) % args.log_every == 0 or it == 0:
            print(
                f"interleaved {it + 1}: policy loss {out['skill_dt_training/train_loss_mean']:.4f} "
                f"(skill error {out['skill_dt_training/skill_error']:.3f}), "
                f"decoder action loss {out['skill_quantized_training/loss_mean']:.4f}",
                flush=True,
            )
    bar.close()
    timing["interleaved_s_per_iter"] = (time.time() - t0) / max(1, dt_config["max_iters"])
    global_step = sq_config["max_iters"] + dt_config["max_iters"]
    return dict(
        skill_model=skill_model,
        policy=policy,
        sq_trainer=sq_trainer,
        dt_trainer=dt_trainer,
        train_info=train_info,
        prompt_trajectories_list=prompt_trajectories_list,
        timing=timing,
        global_step=global_step,
        n_params=n_params,
    )


# ----------------------------------------------------------------------------------------------
# Evaluation: their deployment loop as an agent of evaluate.run_episodes
# ----------------------------------------------------------------------------------------------
def official_eval_prompt(off, run: dict, tasks: list[str], variant: dict):
    """Their eval_iteration_multienv's prompt draw: get_all_prompt (draws from each task's prompt set, numpy's
    global RNG), skill codes -> codebook embeddings. -> draw(n) -> [states, skills, rtg, timesteps, mask], n
    draws per task, task-major (batch = tasks x n); their evaluation calls draw(1) once; None without prompts."""
    dt_trainer, skill_model, policy = run["dt_trainer"], run["skill_model"], run["policy"]
    if dt_trainer.config["no_prompt"]:
        return None
    if not dt_trainer.config["preprocess_skill"]:
        raise GoSkillError("their skill_dt.json: preprocess_skill false is not supported by official_parity.py")
    fn = off.get_all_prompt(
        run["prompt_trajectories_list"],
        run["train_info"],
        tasks,
        dt_trainer.config["stochastic_prompt"],
        variant["no_state_normalize"],
        keys=dt_trainer.data_keys,
        interval_length=dt_trainer.skill_length,
    )
    if policy.no_rtg:
        raise GoSkillError("their config: no_rtg true is not supported by official_parity.py")

    def draw(n: int) -> list[torch.Tensor]:
        prompt = list(fn(n, dt_trainer.prompt_episode, dt_trainer.prompt_length))
        if dt_trainer.embed_skill_encode:
            with torch.no_grad():
                prompt[1] = skill_model.vq_codes_to_encodes(prompt[1])
        return prompt

    return draw


class OfficialAgent:
    """Their skill_dt_evaluate_episode_rtg as an agent of evaluate.run_episodes (reset / act / observe /
    skill_usage): at t % H == 0 the skill policy (their get_skill: the last `max_length` decisions of
    (rtg, normalised state, skill code), left-padded, with the task's prompt) picks a skill (argmax); in
    between their decoder (get_action: the states since the decision, right-padded to H) acts. The
    return-to-go starts at the task's target / scale and drops by every reward / scale."""

    def __init__(self, policy, skill_model, draw_prompt, tasks, train_info, variant, eval_prompt="per-task"):
        """draw_prompt: official_eval_prompt's draw(n) (None: no prompt). per-task: one draw(1) now, for every
        episode of the run (their rule); per-episode: a draw(N) at every reset, env j taking its own draw."""
        self.policy, self.skill_model, self.draw_prompt = policy, skill_model, draw_prompt
        self.per_episode = eval_prompt == "per-episode"
        self.prompt_all = None if draw_prompt is None or self.per_episode else draw_prompt(1)
        self.task_index = {t: i for i, t in enumerate(tasks)}
        info = [train_info[t] for t in tasks]
        # their skill_dt_eval_vec_episodes: float32 per-task arrays
        self.targets = np.array([i["env_targets"][0] for i in info], np.float32)
        self.scales = np.array([i["scale"] for i in info], np.float32)
        self.means = torch.from_numpy(np.array([i["state_mean"] for i in info], np.float32))
        self.stds = torch.from_numpy(np.array([i["state_std"] for i in info], np.float32))
        self.normalize = not variant["no_state_normalize"]
        self.H, self.vq_size = policy.skill_length, skill_model.vq_size
        self.skill = types.SimpleNamespace(M=policy.n_codebook)  # evaluate_and_write's usage heatmap reads .M

    def reset(self, env_tasks: list[str]) -> None:
        ti = np.array([self.task_index[t] for t in env_tasks])
        self.N = len(ti)
        if self.draw_prompt is None:
            self.prompt = None
        elif self.per_episode:  # row ti[j] * N + j of draw(N): env j's own draw for its task
            rows = torch.as_tensor(ti) * self.N + torch.arange(self.N)
            self.prompt = [p[rows] for p in self.draw_prompt(self.N)]
        else:
            self.prompt = [p[torch.as_tensor(ti)] for p in self.prompt_all]
        self.state_mean, self.state_std = self.means[ti].unsqueeze(1), self.stds[ti].unsqueeze(1)
        self.scale = self.scales[ti]
        target = torch.from_numpy(self.targets[ti] / self.scale).reshape(self.N, 1, 1)
        self.target_return = target.double()  # their loop: float64 once the first reward/scale is subtracted
        self.timesteps = torch.zeros((self.N, 1), dtype=torch.long)
        S = self.means.shape[1]
        self.skill_states = torch.zeros((self.N, 0, S))
        self.skill_skills = torch.zeros((self.N, 0), dtype=torch.long)
        self.skill_skill_encodes = torch.zeros((self.N, 0, self.vq_size))
        self.skill_rtgs = torch.zeros((self.N, 0, 1), dtype=torch.float64)
        self.skill_timesteps = torch.zeros((self.N, 0), dtype=torch.long)
        self.t, self.decisions, self.idx = 0, [], None
        self.policy.eval()
        self.skill_model.eval()

    def _norm(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.state_mean) / self.state_std if self.normalize else s

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        N = self.N
        cur_state = torch.from_numpy(np.asarray(obs)).to(dtype=torch.float32).reshape(N, 1, -1)
        if self.t % self.H == 0:
            self.skill_states = torch.cat([self.skill_states, cur_state], dim=1)
            self.skill_skills = torch.cat([self.skill_skills, torch.zeros((N, 1), dtype=torch.long)], dim=1)
            self.skill_skill_encodes = torch.cat([self.skill_skill_encodes, torch.zeros((N, 1, self.vq_size))], dim=1)
            self.skill_rtgs = torch.cat([self.skill_rtgs, self.target_return], dim=1)
            self.skill_timesteps = torch.cat([self.skill_timesteps, self.timesteps // self.H], dim=1)
            new_skill = self.policy.get_skill(
                self._norm(self.skill_states).to(dtype=torch.float32),
                self.skill_skills.to(dtype=torch.long),
                self.skill_skill_encodes.to(dtype=torch.float32),
                self.skill_rtgs.to(dtype=torch.float32),
                self.skill_timesteps.to(dtype=torch.long),
                prompt=self.prompt,
            )
            self.skill_skills[:, -1] = new_skill
            self.skill_skill_encodes[:, -1] = self.skill_model.vq_codes_to_encodes(new_skill)
            self.decisions.append(new_skill.clone())
            self.idx = new_skill
            self.action_skills = self.skill_skills[:, -1:]
            self.action_states = torch.zeros((N, 0, cur_state.shape[-1]))
            self.action_actions = torch.zeros((N, 0, self.policy.act_dim))
        self.action_states = torch.cat([self.action_states, cur_state], dim=1)
        self.action_actions = torch.cat([self.action_actions, torch.zeros((N, 1, self.policy.act_dim))], dim=1)
        new_action = self.skill_model.get_action(
            self._norm(self.action_states).to(dtype=torch.float32),
            self.action_actions.to(dtype=torch.float32),
            self.action_skills.to(dtype=torch.long),
        )
        self.action_actions[:, -1] = new_action
        self.timesteps = self.timesteps + 1
        self.t += 1
        return new_action.detach().cpu().numpy()

    def observe(self, rewards: np.ndarray) -> None:
        # mode 'normal': target_return -= reward / scale after every env step
        self.target_return = self.target_return - torch.from_numpy(np.asarray(rewards) / self.scale).reshape(-1, 1, 1)

    def skill_usage(self) -> torch.Tensor | None:
        return torch.stack(self.decisions, 1) if self.decisions else None  # [N, decisions]


# ----------------------------------------------------------------------------------------------
def save_outputs(run: dict, variant: dict, out_dir: str) -> None:
    """config.json (the variant, as main_skill_dt.py writes it) and the two models by their save_model."""
    v = dict(variant)
    for key in ("total_state_mean", "total_state_std"):
        if key in v:
            v[key] = np.asarray(v[key]).tolist()
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(v, f, indent=4)
    postfix = f"_TRAIN_{variant['data_mode']}_iter_{run['global_step']}"
    for trainer in (run["sq_trainer"], run["dt_trainer"]):
        trainer.save_model(env_name=variant["env"], postfix=postfix, folder=Path(out_dir))


def main(args: Args) -> None:
    require_counts(
        ("--n-layers", args.n_layers),
        ("--d-model", args.d_model),
        ("--n-heads", args.n_heads),
        ("--horizon", args.horizon),
        ("--n-codes", args.n_codes),
        ("--code-dim", args.code_dim),
        ("--context-len", args.context_len),
        ("--prompt-len", args.prompt_len),
        ("--prompt-episodes", args.prompt_episodes),
        ("--prompt-top-episodes", args.prompt_top_episodes),
        ("--skill-batch-size", args.skill_batch_size),
        ("--policy-batch-size", args.policy_batch_size),
        ("--warmup-steps", args.warmup_steps),
        ("--episodes-per-task", args.episodes_per_task),
        ("--envs-per-task", args.envs_per_task),
        ("--log-every", args.log_every),
    )
    require_counts(("--extract-iters", args.extract_iters), ("--policy-iters", args.policy_iters), minimum=0)
    require(args.d_model % args.n_heads == 0, "--d-model", args.d_model, f"a multiple of --n-heads {args.n_heads}")
    require(args.horizon <= EPISODE_LEN, "--horizon", args.horizon, f"at most {EPISODE_LEN}")
    tasks = resolve_tasks(args.tasks)
    require(  # their get_batch_for_skill draws batch x tasks // (skills in use) windows per skill: 0 crashes
        args.skill_batch_size * len(tasks) >= args.n_codes,
        "--skill-batch-size",
        args.skill_batch_size,
        f"at least --n-codes {args.n_codes} / {len(tasks)} tasks (their resampling needs a window per skill)",
    )
    off = import_official(args.official_dir)
    ensure_writable(args.output_dir)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 0)) or os.cpu_count() or 1)
    data = load_datasets(args.data_dir, tasks, args.data_quality)
    benchmark_seed = data[tasks[0]]["metadata"]["benchmark_seed"]
    variant, changed = official_variant(off, args, DATA_MODE[args.data_quality])
    for key, old, new in changed:
        print(f"official config {key}: {old} -> {new}")
    t_start = time.time()
    run = train_official(off, args, data, tasks, variant)
    train_s = time.time() - t_start
    save_outputs(run, variant, args.output_dir)
    t = run["timing"]
    print(
        f"training: {train_s:.0f}s; extraction {t['extraction_s_per_iter']:.4f} s/iter, "
        f"interleaved (policy + decoder) {t['interleaved_s_per_iter']:.4f} s/iter, labelling {t['labelling_s']:.1f}s"
    )

    rules = ("per-episode", "per-task") if args.eval_prompt == "both" else (args.eval_prompt,)
    rng_after_training = (np.random.get_state(), torch.get_rng_state(), random.getstate())
    trained = compute_record(types.SimpleNamespace(bf16=False, cuda=False))  # their code: fp32 on the CPU here
    policy_ck = {"benchmark_seed": benchmark_seed, "policy": METHOD, "compute": trained, "skill_compute": trained}
    extra = {
        "method": METHOD,
        "official_dir": args.official_dir,
        "data_dir": args.data_dir,
        "data_quality": args.data_quality,
        "official_overrides": [{"key": k, "official": o, "used": n} for k, o, n in changed],
        "target_returns": {tk: float(run["train_info"][tk]["env_targets"][0]) for tk in tasks},
        "train_seconds": train_s,
        "timing": t,
        "n_params": run["n_params"],
    }
    for rule in rules:  # results.json in --output-dir last: compare.sh reads it as "this run is done"
        np.random.set_state(rng_after_training[0])  # their prompt draw: numpy's global RNG
        torch.set_rng_state(rng_after_training[1])
        random.setstate(rng_after_training[2])
        draw = official_eval_prompt(off, run, tasks, variant)
        agent = OfficialAgent(
            run["policy"], run["skill_model"], draw, tasks, run["train_info"], variant, eval_prompt=rule
        )
        out = args.output_dir if rule == rules[-1] else os.path.join(args.output_dir, rule)
        ensure_writable(out)
        evaluate_and_write(agent, policy_ck, tasks, args, {**extra, "eval_prompt": rule}, out)


if __name__ == "__main__":
    cli(main, Args)
