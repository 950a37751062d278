"""Stage 1 of GO-Skill: the offline multi-task MetaWorld v3 dataset.

Reads:  nothing (it runs MetaWorld).
Writes: `<data-dir>/<task>.npz`, one file per task (schema: docs/data.md, "Dataset schema").

Paper: appendix A. The paper's data is SAC-Replay (He et al., 2023): a SAC agent is trained
from scratch on each task with random goals, and *every* transition it sees, in collection
order, is the dataset, so it spans random to expert behaviour. Near-Optimal is the whole
replay, Sub-Optimal its first 50 % (a choice made at load time here, see `load_task_dataset`).

Two behaviours:
  --behavior sac       CleanRL-style SAC (twin Q, target nets, automatic entropy tuning,
                       256x256 MLPs), the paper's data. 2M steps per task is a cluster job:
                       one task per job (docs/data.md, "Cluster-scale SAC collection").
  --behavior scripted  MetaWorld's scripted expert plus Gaussian action noise whose std decays
                       over the task's episodes from --noise-start to --noise-end (--noise-schedule
                       linear or quadratic): a fast stand-in for the random -> expert progression of
                       SAC-Replay.

Run:
  python collect_sac.py --behavior scripted --tasks mt10 --episodes-per-task 50 --num-workers 2
  python collect_sac.py --tasks reach-v3 --total-timesteps 2000000        # SAC, one task

Every later stage reads the data through `load_datasets` / `load_task_dataset` of goskill_utils.py.
The envs, task sets and start positions are goskill_env.py's (shared with evaluation). Reading order:
Args; the scripted behaviour; SAC (networks, agent, replay = dataset); the per-task collection loop; main.
The resumable SAC checkpoint is goskill_utils.CollectionCheckpoint; the data picture and split tables printed
after a collection are goskill_report.py's `summarize_datasets`.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import random
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from goskill_env import GoalSampler, make_task_env, resolve_tasks, task_seed
from goskill_report import summarize_datasets
from goskill_utils import (
    ACT_DIM,
    EPISODE_LEN,
    FORMAT_VERSION,
    OBS_DIM,
    CollectionCheckpoint,
    DatasetError,
    GoSkillError,
    cli,
    device_line,
    empty_episodes,
    ensure_writable,
    load_datasets,
    load_task_dataset,
    make_writer,
    native_bf16,
    package_versions,
    pick_device,
    progress,
    require,
    require_counts,
    save_npz_atomic,
)

warnings.filterwarnings("ignore", message="Constant.s. may be too high")  # MetaWorld scripted policies


@dataclass
class Args:
    exp_name: str = "collect_sac"
    """the name of this experiment (TensorBoard run name prefix)"""
    seed: int = 1
    """seed of the behaviour policy (action noise, SAC initialisation and sampling)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """use CUDA for the SAC networks (off by default: a 256x256 MLP at batch 256 with one env step per update is
    bound by per-step launches and transfers, so one CPU thread is as fast; each worker would also open its own
    CUDA context on GPU 0)"""
    track: bool = False
    """mirror the TensorBoard logs to Weights & Biases (`pip install wandb`; project $WANDB_PROJECT or go-skill)"""
    data_dir: str = "data"
    """folder that receives `<task>.npz`"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train, ml45-test) or a comma list of task names"""
    benchmark_seed: int = 0
    """seed of `metaworld.MT1(task, seed=...)` (the env's task data; with --goals fixed also the 50 goals)"""
    goals: Literal["random", "fixed"] = "random"
    """random: the paper's random-goal setting, a fresh object/goal position at every reset from the env's
    seeded RNG; fixed: MetaWorld's convention, episode e on the e mod 50-th of the 50 pre-sampled goals"""
    behavior: Literal["sac", "scripted"] = "sac"
    """`sac`: SAC-Replay (the paper's data); `scripted`: noisy scripted expert (fast stand-in)"""
    overwrite: bool = False
    """re-collect tasks whose complete file already exists (default: skip them)"""
    num_workers: int = 1
    """tasks run in this many processes on one machine, one thread each"""
    # --behavior scripted
    episodes_per_task: int = 200
    """scripted: number of full 500-step episodes per task"""
    noise_start: float = 1.0
    """scripted: Gaussian action-noise std of the first (non-random) episode"""
    noise_end: float = 0.0
    """scripted: action-noise std of the last episode (--noise-schedule decides the decay in between)"""
    noise_schedule: Literal["linear", "quadratic"] = "linear"
    """scripted: std over the noisy episodes (u = 0 -> 1): linear end + (start - end)(1 - u), quadratic (1 - u)^2"""
    random_episodes: int = 0
    """scripted: the first episodes use uniform random actions (like SAC's warm-up)"""
    # --behavior sac (CleanRL sac_continuous_action.py defaults unless noted)
    total_timesteps: int = 2_000_000
    """sac: environment steps per task (paper: 2M transitions per task); rounded up to whole episodes"""
    learning_starts: int = 5_000
    """sac: uniform random actions before the first gradient update"""
    batch_size: int = 256
    """sac: batch size sampled from the replay (the replay is the dataset itself)"""
    gamma: float = 0.99
    """sac: discount factor"""
    tau: float = 0.005
    """sac: target smoothing coefficient"""
    policy_lr: float = 3e-4
    """sac: learning rate of the actor"""
    q_lr: float = 1e-3
    """sac: learning rate of the Q networks and the entropy temperature"""
    policy_frequency: int = 2
    """sac: delayed actor updates (TD3 style): this many actor updates every this many steps"""
    target_network_frequency: int = 1
    """sac: target networks updated every this many steps"""
    alpha: float = 0.2
    """sac: entropy temperature when --no-autotune"""
    autotune: bool = True
    """sac: automatic entropy tuning"""
    matmul_precision: Literal["highest", "medium"] = "medium"
    """sac: `medium` lets fp32 matrix products run in bf16 with fp32 accumulation (AMX / avx512_bf16 CPUs,
    TF32-class GPUs; `torch.set_float32_matmul_precision`), faster, at bf16 rounding of the inputs; a CPU
    without bf16 instructions runs `highest` (the data's metadata records `sac_matmul_precision`)"""
    eval_every: int = 50_000
    """sac: evaluate the deterministic policy every this many steps (logged to TensorBoard)"""
    eval_episodes: int = 10
    """sac: episodes per evaluation (goals in turn)"""
    checkpoint_every: int = 50_000
    """sac: write the agent and the data collected so far every this many steps"""
    stop_after: int | None = None
    """sac: leave after this many steps of this invocation, as a time-limited cluster job would be
    killed (the last periodic checkpoint survives; `--resume` continues from it)"""
    resume: bool = False
    """sac: continue from `<data-dir>/sac_checkpoints/<task>.pt` without losing or duplicating transitions"""


# ----------------------------------------------------------------------------------------------
# The dataset file's metadata (the file itself: goskill_utils.save_npz_atomic, its loader load_datasets)
# ----------------------------------------------------------------------------------------------
class Interrupted(GoSkillError):
    """A run stopped on purpose before it finished (SAC `--stop-after`)."""


def make_metadata(task: str, args: Args, **extra) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "task": task,
        "benchmark_seed": args.benchmark_seed,
        "behavior": args.behavior,
        "goals": args.goals,
        "env_seed": task_seed(args.seed, task),
        "args": asdict(args),
        "packages": package_versions(),
        **extra,
    }


# ----------------------------------------------------------------------------------------------
# --behavior scripted: noisy scripted expert
# ----------------------------------------------------------------------------------------------
def noise_schedule(args: Args) -> np.ndarray:
    """Per-episode action-noise std from noise_start to noise_end, linear or quadratic in the episode index
    (--noise-schedule); inf marks random episodes."""
    n = args.episodes_per_task
    m = max(n - args.random_episodes, 1)
    std = np.linspace(args.noise_start, args.noise_end, m)
    if args.noise_schedule == "quadratic":  # (1 - u)^2 in place of (1 - u), u = 0 -> 1 over the m episodes
        std = args.noise_end + (args.noise_start - args.noise_end) * np.linspace(1.0, 0.0, m) ** 2
    std = np.concatenate([np.full(args.random_episodes, np.inf), std])[:n]
    return std.astype(np.float32)


def collect_scripted(task: str, args: Args, position: int = 0) -> tuple[dict, dict]:
    from metaworld.policies import ENV_POLICY_MAP

    env, goals = make_task_env(task, args.benchmark_seed)
    sampler = GoalSampler(env, goals, args.goals, task_seed(args.seed, task))
    policy = ENV_POLICY_MAP[task]()
    rng = np.random.default_rng(task_seed(args.seed, task))
    n = args.episodes_per_task
    d = empty_episodes(n, len(env._last_rand_vec))
    stds = noise_schedule(args)
    for ep in progress(range(n), desc=task, position=position, leave=False):
        d["goal_index"][ep] = sampler.goal_index()
        obs, d["rand_vec"][ep] = sampler.reset()
        d["observations"][ep, 0] = obs
        noise = stds[ep] * rng.standard_normal((EPISODE_LEN, ACT_DIM))
        random_actions = np.isinf(stds[ep])
        obs_l, act_l, step_l = [], [], []  # filled per step, stored per episode (less per-step overhead)
        for t in range(EPISODE_LEN):
            if random_actions:
                act = rng.uniform(-1.0, 1.0, ACT_DIM)
            else:
                act = np.clip(policy.get_action(obs) + noise[t], -1.0, 1.0)
            act = act.astype(np.float32)  # step with exactly the stored action, so replays match
            obs, rew, term, trunc, info = env.step(act)
            obs_l.append(obs)
            act_l.append(act)
            step_l.append((rew, term, trunc, info["success"] > 0))
        d["observations"][ep, 1:] = obs_l
        d["actions"][ep] = act_l
        rew, term, trunc, succ = zip(*step_l)
        d["rewards"][ep], d["terminals"][ep], d["timeouts"][ep], d["success"][ep] = rew, term, trunc, succ
    d["noise_std"] = np.where(np.isinf(stds), -1.0, stds).astype(np.float32)  # -1 = uniform random
    return d, make_metadata(task, args)


# ----------------------------------------------------------------------------------------------
# --behavior sac: SAC whose replay buffer is the dataset
# ----------------------------------------------------------------------------------------------
# The algorithm is CleanRL's sac_continuous_action.py, unchanged: twin Q 256x256 and target nets,
# a tanh-Gaussian actor 256x256, batch 256, one critic update per env step, `policy_frequency`
# actor (and temperature) updates every `policy_frequency` steps, Polyak targets, automatic
# entropy tuning with the temperature loss on a fresh actor sample. What differs is only how it is
# computed, for speed on one CPU core (measured side by side in docs/data.md, "SAC speed"):
#   - the two critics are one batched MLP (`TwinQ`: one `baddbmm` per layer for both);
#   - the replay buffer is the dataset's own arrays, seen as torch tensors (no copy, no numpy ->
#     torch conversion per batch), sampled with torch's RNG;
#   - the actor's backward stops at its own parameters (`backward(inputs=...)`), so no critic weight
#     gradients are computed and thrown away; fused Adam; one `_foreach_lerp_` for the targets;
#   - the tanh-Gaussian log-density is written out (no torch.distributions objects per call);
#   - no host sync per step (the temperature stays a tensor; `.item()` only when logged).
LOG_STD_MIN, LOG_STD_MAX = -5, 2
SAC_CKPT_VERSION = 2  # 2: TwinQ, torch-sampled batches, data in append-only chunks


class TwinQ(nn.Module):
    """SAC's two critics Q_1, Q_2 (obs, action) -> value as one MLP with a leading member axis:
    layer weights [2, in, out]. Same maths and same initialisation as two nn.Linear stacks."""

    def __init__(self, hidden: int = 256, n: int = 2):
        super().__init__()
        sizes = [OBS_DIM + ACT_DIM, hidden, hidden, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = fan_in**-0.5  # nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
            self.weights.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs, act):  # [B, 39], [B, 4] -> [2, B]
        h = torch.cat([obs, act], -1).expand(len(self.weights[0]), -1, -1)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            h = F.relu(h) if i < len(self.weights) - 1 else h
        return h.squeeze(-1)


class Actor(nn.Module):
    """Tanh-squashed Gaussian; MetaWorld's action space is [-1, 1], so no rescaling."""

    def __init__(self, hidden: int = 256):
        super().__init__()
        self.fc1 = nn.Linear(OBS_DIM, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc_mean = nn.Linear(hidden, ACT_DIM)
        self.fc_logstd = nn.Linear(hidden, ACT_DIM)

    def forward(self, x):
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.fc_mean(x), log_std

    def sample(self, x):
        """a = tanh(mean + std * eps) and log pi(a|x) with the tanh correction ([B, 4], [B])."""
        mean, log_std = self(x)
        eps = torch.randn_like(mean)
        y = torch.tanh(mean + log_std.exp() * eps)
        log_normal = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        return y, (log_normal - torch.log(1 - y.pow(2) + 1e-6)).sum(-1)

    def mode(self, x):
        return torch.tanh(self(x)[0])


class SAC:
    """The agent and its update (CleanRL's training step, see the section comment)."""

    def __init__(self, args: Args, device):
        self.args, self.device = args, device
        self.actor = Actor().to(device)
        self.qf = TwinQ().to(device)
        self.qf_target = TwinQ().to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        fused = dict(fused=True)  # one kernel per optimizer step (CPU and CUDA)
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.q_lr, **fused)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.policy_lr, **fused)
        self.target_entropy = -float(ACT_DIM)
        self.log_alpha = torch.zeros(1, requires_grad=True, device=device)
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=args.q_lr, **fused)
        self.alpha = self.log_alpha.exp().detach() if args.autotune else torch.tensor(args.alpha, device=device)
        self.actor_params = list(self.actor.parameters())
        self.actor_loss = torch.zeros((), device=device)

    def td_target(self, rew, done, next_obs):
        """y = r + gamma (1 - done) (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s')."""
        with torch.no_grad():
            next_a, next_logp = self.actor.sample(next_obs)
            min_q_next = self.qf_target(next_obs, next_a).min(0).values - self.alpha * next_logp
            return rew + (1 - done) * self.args.gamma * min_q_next

    def update(self, obs, act, rew, done, next_obs, global_step: int) -> dict:
        args = self.args
        target_q = self.td_target(rew, done, next_obs)
        q = self.qf(obs, act)  # [2, B]
        qf_loss = (q - target_q).pow(2).mean(1).sum()  # = MSE(Q_1) + MSE(Q_2)
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()

        if global_step % args.policy_frequency == 0:  # delayed, then `policy_frequency` updates at once
            for _ in range(args.policy_frequency):
                pi, log_pi = self.actor.sample(obs)
                self.actor_loss = (self.alpha * log_pi - self.qf(obs, pi).min(0).values).mean()
                self.actor_optimizer.zero_grad()
                self.actor_loss.backward(inputs=self.actor_params)  # critic weights get no gradient
                self.actor_optimizer.step()
                if args.autotune:
                    with torch.no_grad():
                        _, log_pi = self.actor.sample(obs)
                    alpha_loss = (-self.log_alpha.exp() * (log_pi + self.target_entropy)).mean()
                    self.a_optimizer.zero_grad()
                    alpha_loss.backward()
                    self.a_optimizer.step()
                    self.alpha = self.log_alpha.exp().detach()
        if global_step % args.target_network_frequency == 0:  # theta' <- tau theta + (1 - tau) theta'
            with torch.no_grad():
                torch._foreach_lerp_(list(self.qf_target.parameters()), list(self.qf.parameters()), args.tau)
        return {"qf_loss": qf_loss, "qf_values": q[0], "actor_loss": self.actor_loss}

    def act(self, obs):
        with torch.no_grad():
            return self.actor.sample(obs[None])[0][0].cpu().numpy()

    def act_deterministic(self, obs):
        with torch.no_grad():
            return self.actor.mode(torch.as_tensor(obs, dtype=torch.float32, device=self.device)[None])[0].cpu().numpy()

    def modules(self) -> dict:
        return dict(
            actor=self.actor,
            qf=self.qf,
            qf_target=self.qf_target,
            q_optimizer=self.q_optimizer,
            actor_optimizer=self.actor_optimizer,
            a_optimizer=self.a_optimizer,
        )

    def state_dict(self) -> dict:
        out = {k: m.state_dict() for k, m in self.modules().items()}
        out["log_alpha"] = self.log_alpha.detach().cpu()
        return out

    def load_state_dict(self, state: dict) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(state[k])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        if self.args.autotune:
            self.alpha = self.log_alpha.exp().detach()


class Replay:
    """The dataset's arrays as SAC's replay buffer: torch views of the same memory, no copy.

    Transition k (episode e = k // 500, step s = k % 500) is observation row e*501 + s, action,
    reward and terminal k, next observation row e*501 + s + 1 (each episode stores s_0..s_500).
    Terminals only stop the bootstrap: a timeout at step 500 bootstraps, as in CleanRL.
    """

    def __init__(self, d: dict, device):
        self.device = device
        self.obs = torch.from_numpy(d["observations"]).view(-1, OBS_DIM)
        self.act = torch.from_numpy(d["actions"]).view(-1, ACT_DIM)
        self.rew = torch.from_numpy(d["rewards"]).view(-1)
        self.term = torch.from_numpy(d["terminals"]).view(-1)

    def observation(self, row: int):
        return self.obs[row].to(self.device)

    def batch(self, k):
        """(obs, action, reward, done, next obs) of transitions `k` (a LongTensor), on the device."""
        row = k + k // EPISODE_LEN
        out = self.obs[row], self.act[k], self.rew[k], self.term[k].float(), self.obs[row + 1]
        return tuple(x.to(self.device, non_blocking=True) for x in out)

    def sample(self, n_seen: int, batch_size: int):
        """A uniform batch of the first `n_seen` transitions (torch's RNG, checkpointed)."""
        return self.batch(torch.randint(0, n_seen, (batch_size,)))


def sac_setup(task: str, args: Args):
    """Seeds, float precision and device of one task's SAC run. -> (seed, device)."""
    seed = task_seed(args.seed, task)
    random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    # Denormal floats (Adam's second moments of tiny gradients) are ~100x slower on x86 CPUs; flushing
    # them to zero changes nothing measurable and gives ~1.13x here (docs/data.md, "SAC speed").
    torch.set_flush_denormal(True)
    device = pick_device(args.cuda, warn=False)  # main warns once
    torch.set_float32_matmul_precision(matmul_precision(device, args))
    return seed, device


def matmul_precision(device: torch.device, args: Args) -> str:
    """`medium` on a CPU only where bf16 is native: on an AVX-512 CPU without avx512_bf16 / AMX it gave bit-identical
    updates at 0.82-1.00x `highest`'s speed (docs/data.md, "SAC speed")."""
    return "highest" if device.type == "cpu" and not native_bf16(device) else args.matmul_precision


def rng_states(rng: np.random.Generator, samplers: dict) -> dict:
    """The warm-up's action stream and the envs' position streams, as the agent checkpoint stores them."""
    out = {"numpy_rng": json.dumps(rng.bit_generator.state)}
    for key, smp in samplers.items():
        out[f"{key}_rng"], out[f"{key}_episode"] = json.dumps(smp.env.np_random.bit_generator.state), smp.episode
    return out


def resume_sac(task: str, args: Args, ckpt: CollectionCheckpoint, agent: SAC, d: dict, rng, samplers: dict) -> int:
    """--resume: agent, data so far and every random stream from the last checkpoint. -> the step to go on at."""
    if not args.resume:
        return 0
    if not os.path.exists(ckpt.agent_path):  # a job array's first start passes --resume too
        print(f"[{task}] --resume: no checkpoint at {ckpt.agent_path}; starting fresh")
        return 0
    keys = ("total_timesteps", "benchmark_seed", "seed", "goals", "batch_size", "learning_starts")
    start, states = ckpt.restore(d, "sac_ckpt_version", SAC_CKPT_VERSION, {k: getattr(args, k) for k in keys})
    agent.load_state_dict(states)
    torch.set_rng_state(states["torch_rng"])
    rng.bit_generator.state = json.loads(states["numpy_rng"])
    for key, smp in samplers.items():
        smp.env.np_random.bit_generator.state = json.loads(states[f"{key}_rng"])
        smp.episode = int(states[f"{key}_episode"])
    print(f"[{task}] resumed at step {start}")
    return start


def evaluate_policy(agent: SAC, sampler: GoalSampler, episodes: int) -> tuple[float, float]:
    """The deterministic policy (tanh of the mean) on `episodes` fresh positions: (success rate, mean return)."""
    succ, rets = [], []
    for _ in range(episodes):
        o, _ = sampler.reset()
        s, ret = False, 0.0
        for _ in range(EPISODE_LEN):
            o, r, _, _, info = sampler.env.step(agent.act_deterministic(o))
            s, ret = s or info["success"] > 0, ret + r
        succ.append(s)
        rets.append(ret)
    return float(np.mean(succ)), float(np.mean(rets))


def log_update(writer, losses: dict, agent: SAC, step: int) -> None:
    """CleanRL's SAC scalars (every 100 steps)."""
    writer.add_scalar("losses/qf_loss", losses["qf_loss"].item() / 2.0, step)
    writer.add_scalar("losses/qf1_values", losses["qf_values"].mean().item(), step)
    writer.add_scalar("losses/actor_loss", losses["actor_loss"].item(), step)
    writer.add_scalar("losses/alpha", agent.alpha.item(), step)


def collect_sac(task: str, args: Args, position: int = 0) -> tuple[dict, dict]:
    """One SAC run on one task (CleanRL's sac_continuous_action loop); every transition is stored. -> (data, meta)."""
    seed, device = sac_setup(task, args)
    rng = np.random.default_rng(seed)  # the warm-up's uniform actions
    n_ep = -(-args.total_timesteps // EPISODE_LEN)  # whole episodes
    total = n_ep * EPISODE_LEN
    env, goals = make_task_env(task, args.benchmark_seed)
    eval_env, _ = make_task_env(task, args.benchmark_seed)
    samplers = {
        "env": GoalSampler(env, goals, args.goals, seed),
        "eval_env": GoalSampler(eval_env, goals, args.goals, task_seed(args.seed, task, "sac-eval")),
    }
    d = empty_episodes(n_ep, len(env._last_rand_vec))
    agent = SAC(args, device)
    ckpt = CollectionCheckpoint(args.data_dir, task)
    start = resume_sac(task=task, args=args, ckpt=ckpt, agent=agent, d=d, rng=rng, samplers=samplers)
    saved_episodes = start // EPISODE_LEN
    replay = Replay(d, device)
    writer = make_writer(args, f"{task}__{args.exp_name}__{args.seed}")
    t0 = t_learn = time.time()  # t_learn: when the gradient updates start (for the steps/s with updates)
    bar = progress(total=total, initial=start, desc=task, position=position, leave=False, mininterval=1.0)
    for global_step in range(start, total):
        ep, t = divmod(global_step, EPISODE_LEN)
        if global_step == args.learning_starts:
            t_learn = time.time()
        if t == 0:
            d["goal_index"][ep] = samplers["env"].goal_index()
            d["observations"][ep, 0], d["rand_vec"][ep] = samplers["env"].reset()
        if global_step < args.learning_starts:
            action = rng.uniform(-1.0, 1.0, ACT_DIM).astype(np.float32)  # stored == executed
        else:
            action = agent.act(replay.observation(ep * (EPISODE_LEN + 1) + t))
        obs, rew, term, trunc, info = env.step(action)
        d["observations"][ep, t + 1] = obs
        d["actions"][ep, t], d["rewards"][ep, t] = action, rew
        d["terminals"][ep, t], d["timeouts"][ep, t], d["success"][ep, t] = term, trunc, info["success"] > 0

        if global_step >= args.learning_starts:
            losses = agent.update(*replay.sample(global_step + 1, args.batch_size), global_step)
            if global_step % 100 == 0:
                log_update(writer, losses, agent, global_step)

        step = global_step + 1
        if t == EPISODE_LEN - 1:
            writer.add_scalar("charts/episodic_return", d["rewards"][ep].sum(), step)
            writer.add_scalar("charts/episodic_success", float(d["success"][ep].any()), step)
            sps = (step - start) / (time.time() - t0)
            writer.add_scalar("charts/SPS", sps, step)
            bar.set_postfix(sps=f"{sps:.0f}", ret=f"{d['rewards'][ep].sum():.0f}")
        if step % args.eval_every == 0 or step == total:
            sr, ret = evaluate_policy(agent, samplers["eval_env"], args.eval_episodes)
            writer.add_scalar("charts/eval_success_rate", sr, step)
            writer.add_scalar("charts/eval_return", ret, step)
            sps = (step - start) / (time.time() - t0)
            print(f"[{task}] step {step}: eval success {sr:.2f} return {ret:.0f} ({sps:.1f} steps/s)", flush=True)
        if step % EPISODE_LEN == 0 and step % args.checkpoint_every == 0 and step < total:
            state = {**agent.state_dict(), "sac_ckpt_version": SAC_CKPT_VERSION, "format_version": FORMAT_VERSION,
                     "args": asdict(args), "torch_rng": torch.get_rng_state(), **rng_states(rng, samplers)}  # fmt: skip
            meta = make_metadata(task, args, partial=True, first_episode=saved_episodes)
            saved_episodes = ckpt.save(state, d, step, saved_episodes, meta)
        if step % 100 == 0:
            bar.update(100)
        if args.stop_after is not None and step - start >= args.stop_after:
            bar.close()
            raise Interrupted(
                f"{task}: stopped after {step - start} steps (--stop-after); "
                "--resume continues from the last checkpoint"
            )
    bar.close()
    now = time.time()
    sps = (total - start) / max(now - t0, 1e-9)
    learn_sps = (total - max(start, args.learning_starts)) / max(now - t_learn, 1e-9)
    print(
        f"[{task}] SAC: {total - start} steps in {now - t0:.0f}s = {sps:.1f} steps/s "
        f"({learn_sps:.1f} steps/s with gradient updates)"
    )
    writer.close()
    return d, make_metadata(
        task,
        args,
        sac_steps_per_second=sps,
        sac_update_steps_per_second=learn_sps,
        sac_matmul_precision=torch.get_float32_matmul_precision(),  # the effective one (see sac_setup)
    )


# ----------------------------------------------------------------------------------------------
# Fan-out over tasks
# ----------------------------------------------------------------------------------------------
def is_complete(path: str, task: str | None = None, args: Args | None = None) -> bool:
    """True: a complete, valid file exists (skip it). False: none, or a broken one (collect again).

    With `task` and `args`, a complete file made with other settings (task, behavior, benchmark
    seed, size) stops the run with one line instead of being silently reused or replaced.
    """
    try:
        d = load_task_dataset(path)
    except DatasetError:
        return False
    if args is None:
        return True
    m = d["metadata"]
    n_ep = args.episodes_per_task if args.behavior == "scripted" else -(-args.total_timesteps // EPISODE_LEN)
    want = {"task": task, "behavior": args.behavior, "benchmark_seed": args.benchmark_seed, "goals": args.goals}
    bad = [f"{k} {m.get(k)} (this run: {v})" for k, v in want.items() if m.get(k) != v]
    if args.behavior == "scripted":  # the behaviour itself: seed and noise settings (older files: linear decay)
        made = {"noise_schedule": "linear", **m.get("args", {})}
        keys = ("seed", "noise_start", "noise_end", "random_episodes", "noise_schedule")
        bad += [f"--{k.replace('_', '-')} {made.get(k)} (this run: {getattr(args, k)})" for k in keys
                if made.get(k) != getattr(args, k)]  # fmt: skip
    if d["rewards"].shape[0] != n_ep:
        bad.append(f"{d['rewards'].shape[0]} episodes (this run: {n_ep})")
    if bad:
        raise DatasetError(
            f"{path}: complete file made with other settings: {', '.join(bad)}; "
            f"pass --overwrite to replace it, or another --data-dir"
        )
    return True


def run_task(job: tuple[str, Args, int]) -> str:
    task, args, position = job

    torch.set_num_threads(1)  # one thread per worker process
    if mp.parent_process() is not None:  # a worker: tqdm's default multiprocessing lock leaks a semaphore
        import threading

        from tqdm import tqdm

        tqdm.set_lock(threading.RLock())
    path = os.path.join(args.data_dir, f"{task}.npz")
    t0 = time.time()
    collect = collect_scripted if args.behavior == "scripted" else collect_sac
    arrays, meta = collect(task, args, position)
    meta["collection_seconds"] = time.time() - t0
    save_npz_atomic(path, arrays, meta)
    if args.behavior == "sac":  # the complete file supersedes the resume checkpoint
        CollectionCheckpoint(args.data_dir, task).remove()
    n = arrays["rewards"].size
    return f"{task}: {n} transitions in {time.time() - t0:.1f}s ({n / (time.time() - t0):.0f} steps/s)"


def check_args(args: Args) -> None:
    require_counts(
        ("--num-workers", args.num_workers),
        ("--episodes-per-task", args.episodes_per_task),
        ("--total-timesteps", args.total_timesteps),
        ("--batch-size", args.batch_size),
        ("--policy-frequency", args.policy_frequency),
        ("--target-network-frequency", args.target_network_frequency),
        ("--eval-every", args.eval_every),
        ("--eval-episodes", args.eval_episodes),
        ("--checkpoint-every", args.checkpoint_every),
    )
    require_counts(("--random-episodes", args.random_episodes), ("--learning-starts", args.learning_starts), minimum=0)
    require(
        args.noise_start >= 0 and args.noise_end >= 0,
        "--noise-start/--noise-end",
        f"{args.noise_start}/{args.noise_end}",
        "action-noise stds >= 0",
    )
    require(0 < args.gamma <= 1, "--gamma", args.gamma, "a discount in (0, 1]")
    require(0 < args.tau <= 1, "--tau", args.tau, "a smoothing coefficient in (0, 1]")
    require(args.stop_after is None or args.stop_after >= 1, "--stop-after", args.stop_after, "a whole number >= 1")


def main(args: Args) -> None:
    check_args(args)
    tasks = resolve_tasks(args.tasks)
    ensure_writable(args.data_dir)
    todo = [t for t in tasks if args.overwrite or not is_complete(os.path.join(args.data_dir, f"{t}.npz"), t, args)]
    for t in tasks:
        if t not in todo:
            print(f"{t}: complete file exists, skipped (--overwrite to re-collect)")
    jobs = [(t, args, i % max(args.num_workers, 1)) for i, t in enumerate(todo)]
    if args.behavior == "sac" and todo:
        device = pick_device(args.cuda)
        print(device_line(device, f"fp32 (matmul precision {matmul_precision(device, args)})", "1 thread per task"))
    t0 = time.time()
    if args.num_workers > 1 and len(jobs) > 1:
        os.environ["OMP_NUM_THREADS"] = "1"
        with mp.get_context("spawn").Pool(args.num_workers) as pool:
            for line in pool.imap_unordered(run_task, jobs):
                print(line, flush=True)
    else:
        for job in jobs:
            print(run_task(job), flush=True)
    if todo:
        print(f"collected {len(todo)} task(s) in {time.time() - t0:.1f}s")

    summarize_datasets(load_datasets(args.data_dir, tasks), args.data_dir)  # the data picture and the split tables


if __name__ == "__main__":
    cli(main, Args)
