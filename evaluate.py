"""Stage 4 of GO-Skill: deployment and random-goal evaluation on MetaWorld v3.

Reads:  the final skill checkpoint (`checkpoints/skills.pt`, after enhancement) and the policy
        checkpoint (`checkpoints/policy.pt`); both models are rebuilt from them alone (the
        prompts live in the policy checkpoint, no dataset is needed).
Writes: `<output-dir>/results.json`, `results.md` (the per-task table),
        `skill_usage_eval.{json,png}` (task x skill usage while acting, paper Figure 7 right).

Paper: Sec. 3.3 and Figure 4 (deployment), Sec. 4 (protocol).

    every H steps (decision point T):  policy(prompt, (r, s, z) history) -> skill index -> codebook -> z_T
    in between:  decoder(z_T, (z_{T,h}, s_{T+h}, a_{T+h}) since T) -> a_t,  z_{T,h} = G(s_t - s_T)

Protocol (paper Sec. 4, appendix A): the random-goal setting. For each task, --episodes-per-task
full 500-step episodes, each on a fresh object and goal position drawn by the env's own RNG from
the "eval" seed stream (`goskill_env.task_seed(..., "eval")`), disjoint from the data's stream;
results.json records every episode's `rand_vec`. `--goals fixed` is MetaWorld's convention instead
(episode e on the e mod 50-th pre-sampled goal). Success = success at any step; return = sum of
the 500 rewards (the paper's metric). Each episode gets its own prompt: the tail of one of the
task's best episodes, drawn by --seed. All episodes of all tasks of a wave step together, with one
batched forward per env step.

Run:  python evaluate.py --skill-checkpoint checkpoints/skills.pt --policy-checkpoint checkpoints/policy.pt
Builds on the two loaders (`extract_skills.load_skill_model`, `train_policy.load_policy`); the skill-usage
plot and the results table: goskill_report.py; envs and start positions: goskill_env.py (the same envs as the data's).

Summaries of several runs (mean +- std over seeds, the Figure 5 chart): scripts/report.py, over goskill_report.py
(the old `evaluate.py --aggregate / --plot` commands still run it).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import torch

from extract_skills import load_skill_model
from goskill_env import GoalSampler, VideoRecorder, check_rendering, make_task_env, resolve_tasks, task_seed
from goskill_report import markdown_table, report, skill_distribution_outputs
from goskill_utils import (
    EPISODE_LEN,
    RESULTS_VERSION,
    CheckpointError,
    cli,
    device_line,
    ensure_writable,
    pick_device,
    require,
    require_counts,
    require_same_skill_set,
    write_json,
    write_text,
)
from goskill_utils import progress as show_progress
from train_policy import load_policy


@dataclass
class Args:
    exp_name: str = "evaluate"
    """the name of this experiment"""
    seed: int = 1
    """seed of the evaluation's positions (its own stream, disjoint from the data's) and prompt draws
    (the policies act deterministically: argmax skill, mean action)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """run the models on CUDA when available"""
    output_dir: str = "results"
    """folder for results.json, results.md and the skill-usage heatmap"""
    skill_checkpoint: str = "checkpoints/skills.pt"
    """final skill model (after enhancement); unused for the DT baselines"""
    policy_checkpoint: str = "checkpoints/policy.pt"
    """policy from train_policy.py or finetune_ml45.py"""
    tasks: str | None = None
    """tasks to evaluate (default: every task of the policy checkpoint)"""
    episodes_per_task: int = 50
    """full 500-step episodes per task, each on a fresh random position (paper: 50)"""
    goals: Literal["random", "fixed"] = "random"
    """random: the paper's random-goal setting; fixed: MetaWorld's 50 pre-sampled goals, episode e on goal e mod 50"""
    envs_per_task: int = 10
    """env instances per task stepped together; episodes run in waves of this many (memory: ~21 MB/env)"""
    target_return: float | None = None
    """return-to-go at the first decision (default: the return of the task's best episode in the data,
    whichever prompt was drawn)"""
    eval_prompt: Literal["per-episode", "per-task"] = "per-episode"
    """per-episode: each evaluation episode draws its prompt from the task's prompt pool (the training's
    --prompt-top-episodes best episodes); per-task: one draw per task, shared by all of that task's episodes
    (the authors' eval_iteration_multienv, their pool of 4)"""
    aggregate: list[str] = field(default_factory=list)
    """instead of evaluating: `scripts/report.py --aggregate` (mean +- std over seeds)"""
    plot: list[str] = field(default_factory=list)
    """instead of evaluating: `scripts/report.py --plot` (the Figure 5 bar chart and its tables)"""
    capture_video: bool = False
    """also record the first --video-episodes evaluation episodes of each task to <output-dir>/videos/ (GIF, or
    MP4 with imageio-ffmpeg), every frame labelled with the task, step, active skill and return, plus a strip of
    8 frames (PNG). The numbers do not change. Headless: MUJOCO_GL=egl (default) or osmesa (libosmesa6)"""
    video_episodes: int = 1
    """--capture-video: episodes recorded per task (at most --envs-per-task)"""
    video_size: int = 240
    """--capture-video: frame width and height in pixels (software rendering: ~0.2 s per 240^2 frame)"""
    video_every: int = 5
    """--capture-video: render every this many env steps (500 / 5 = 100 frames per episode)"""


# ----------------------------------------------------------------------------------------------
# Agents: act(obs [N, S]) -> actions [N, A] for N envs at the same env step; observe(rewards [N])
# ----------------------------------------------------------------------------------------------
class SeqAgent:
    """Deployment of a SeqPolicy (Sec. 3.3). GO-Skill: one policy call every H steps, the skill
    decoder acts in between. DT baselines: H = 1 and the policy's output is the action."""

    def __init__(
        self,
        policy,
        policy_ck: dict,
        skill_model=None,
        target_return: float | None = None,
        device="cpu",
        seed: int = 1,
        eval_prompt: str = "per-episode",
    ):
        self.policy, self.skill, self.device = policy, skill_model, device
        self.prompt_gen = torch.Generator().manual_seed(seed)  # which top episode prompts each evaluation episode
        self.eval_prompt, self.task_prompt = eval_prompt, {}  # per-task: the task's one draw
        self.H = policy_ck["horizon"] if policy_ck["policy"] == "go-skill" else 1
        self.K, self.scale = policy.K, policy_ck["return_scale"]
        self.mean, self.std = policy_ck["obs_mean"].to(device), policy_ck["obs_std"].to(device)
        self.task_index = {t: i for i, t in enumerate(policy_ck["tasks"])}
        self.prompts, self.targets = policy_ck["prompts"], policy_ck["target_returns"]
        self.target_return = target_return
        self.policy_calls = 0  # number of batched policy forwards (tests: exactly one per H steps)

    def reset(self, env_tasks: list[str]) -> None:
        missing = sorted(set(env_tasks) - set(self.task_index))
        if missing:
            raise CheckpointError(f"policy checkpoint: field 'prompts': no prompt for task(s) {', '.join(missing)}")
        ti = torch.tensor([self.task_index[t] for t in env_tasks])
        pool = self.prompts["rtg"].shape[1]
        if self.eval_prompt == "per-task":  # drawn at the task's first episode, kept for the rest
            for i in ti.tolist():
                if i not in self.task_prompt:
                    self.task_prompt[i] = int(torch.randint(0, pool, (1,), generator=self.prompt_gen))
            pe = torch.tensor([self.task_prompt[i] for i in ti.tolist()])
        else:
            pe = torch.randint(0, pool, (len(ti),), generator=self.prompt_gen)  # a fresh prompt per episode
        self.prompt = tuple(self.prompts[k][ti, pe].to(self.device) for k in ("rtg", "states", "tokens", "timesteps"))
        self.task = ti.to(self.device)  # for the MH baselines' per-task heads
        target = [self.target_return if self.target_return is not None else self.targets[t] for t in env_tasks]
        self.rtg = torch.tensor(target, dtype=torch.float32, device=self.device) / self.scale  # current r_T
        self.hist = {k: [] for k in ("rtg", "states", "tokens")}
        self.t, self.decisions, self.reward_since = 0, [], torch.zeros(len(env_tasks), device=self.device)

    @torch.no_grad()
    def decide(self, s_n: torch.Tensor) -> torch.Tensor:
        """A policy call at a decision point: history (r, s, z) of the last K decisions -> token."""
        N = s_n.shape[0]
        self.hist["rtg"].append(self.rtg.clone())
        self.hist["states"].append(s_n)
        self.hist["tokens"].append(torch.zeros(N, self.policy.token_dim, device=self.device))  # not yet chosen
        k0 = max(0, len(self.hist["rtg"]) - self.K)
        n_dec = len(self.hist["rtg"])
        hist = (
            torch.stack(self.hist["rtg"][k0:], 1),
            torch.stack(self.hist["states"][k0:], 1),
            torch.stack(self.hist["tokens"][k0:], 1),
            torch.arange(k0, n_dec, device=self.device).clamp_max(self.policy.max_timestep - 1).repeat(N, 1),
        )
        out = self.policy(hist, self.prompt, self.task)[:, -1]  # prediction at the newest state token
        self.policy_calls += 1
        if self.policy.output == "skill_index":
            idx = out.argmax(-1)
            token = self.skill.skill_embedding(idx)  # skill index -> codebook embedding
            self.decisions.append(idx)
        else:
            idx, token = None, out.float()  # continuous skill embedding, or the action itself (DT)
        self.hist["tokens"][-1] = token
        self.idx = idx
        return token

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        s_n = (torch.as_tensor(obs, dtype=torch.float32, device=self.device) - self.mean) / self.std
        h = self.t % self.H
        if h == 0:  # decision point T: new skill, decoder context and reached-goal reference reset
            if self.t > 0:
                self.rtg = self.rtg - self.reward_since / self.scale
                self.reward_since.zero_()
            token = self.decide(s_n)
            if self.skill is None:  # DT: the policy output is the action
                self.t += 1
                return token.clamp(-1, 1).cpu().numpy()
            self.z_T = token
            self.ctx_s = torch.zeros(s_n.shape[0], self.H, s_n.shape[1], device=self.device)
            self.ctx_a = torch.zeros(s_n.shape[0], self.H, self.skill.act_dim, device=self.device)
        self.ctx_s[:, h] = s_n
        reached = self.skill.goals(self.ctx_s[:, : h + 1]) if self.skill.use_rg else None  # z_{T,h} = G(s_t - s_T)
        a = self.skill.decode(self.z_T, reached, self.ctx_s[:, : h + 1], self.ctx_a[:, : h + 1], self.idx)[:, h]
        self.ctx_a[:, h] = a
        self.t += 1
        return a.float().cpu().numpy()

    def observe(self, rewards: np.ndarray) -> None:
        self.reward_since += torch.as_tensor(rewards, dtype=torch.float32, device=self.device)

    def skill_usage(self) -> torch.Tensor | None:
        return torch.stack(self.decisions, 1).cpu() if self.decisions else None  # [N, decisions]


class ScriptedAgent:
    """MetaWorld's scripted experts, for checking the env, goal and success bookkeeping."""

    def reset(self, env_tasks: list[str]) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.policies = [ENV_POLICY_MAP[t]() for t in env_tasks]

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.stack([np.clip(p.get_action(o), -1, 1) for p, o in zip(self.policies, obs.astype(np.float64))])

    def observe(self, rewards: np.ndarray) -> None:
        pass

    def skill_usage(self):
        return None


# ----------------------------------------------------------------------------------------------
# The evaluation loop
# ----------------------------------------------------------------------------------------------
def run_episodes(
    agent,
    tasks: list[str],
    episodes_per_task: int,
    benchmark_seed: int,
    envs_per_task: int = 10,
    seed: int = 1,
    progress: bool = True,
    goals: str = "random",
    recorder: VideoRecorder | None = None,
) -> dict:
    """Random-goal evaluation (or --goals fixed); waves of envs_per_task envs per task.

    Env i of a task draws its positions from seed `task_seed(seed * 1000 + i, task, "eval")`, a stream
    apart from the data's `task_seed(seed, task)`. Returns per task: success [episodes] (any step),
    returns [episodes] (all 500 steps), rand_vec [episodes] (each episode's position), skill usage, and
    timing (env steps / s of the whole loop, and of the envs alone with random actions for comparison).
    """
    n_env = min(envs_per_task, episodes_per_task)
    samplers, env_tasks = [], []
    for t in tasks:
        for i in range(n_env):
            render = recorder.size if recorder is not None and i < recorder.episodes else None
            env, task_goals = make_task_env(t, benchmark_seed, render_size=render)
            samplers.append(GoalSampler(env, task_goals, goals, task_seed(seed * 1000 + i, t, "eval")))
            env_tasks.append(t)
    out = {t: {"success": [], "returns": [], "rand_vec": [], "usage": []} for t in tasks}
    steps, t_loop = 0, 0.0
    n_waves = -(-episodes_per_task // n_env)
    bar = show_progress(total=n_waves * EPISODE_LEN, desc="evaluate", enabled=progress)
    for wave in range(n_waves):
        live = [k for k, t in enumerate(env_tasks) if wave * n_env + k % n_env < episodes_per_task]
        obs, rand_vecs = [], []
        for k in live:
            samplers[k].episode = wave * n_env + k % n_env  # --goals fixed: episode e on goal e mod 50
            o, rv = samplers[k].reset()
            obs.append(o)
            rand_vecs.append(rv)
        obs = np.stack(obs)
        agent.reset([env_tasks[k] for k in live])
        success, ret = np.zeros(len(live), bool), np.zeros(len(live))
        t0 = time.time()
        for step in range(EPISODE_LEN):
            actions = agent.act(obs)
            if recorder is not None and wave == 0 and step % recorder.every == 0:  # --capture-video
                recorder.capture(step, getattr(agent, "idx", None), [(env_tasks[k], k % n_env, samplers[k].env)
                                                                     for k in live], ret, success)  # fmt: skip
            rew = np.zeros(len(live))
            for j, k in enumerate(live):
                obs[j], rew[j], _, _, info = samplers[k].env.step(actions[j])
                success[j] |= info["success"] > 0
            ret += rew
            agent.observe(rew)
            bar.update(1)
        t_loop += time.time() - t0
        steps += len(live) * EPISODE_LEN
        usage = agent.skill_usage()
        for j, k in enumerate(live):
            out[env_tasks[k]]["success"].append(bool(success[j]))
            out[env_tasks[k]]["returns"].append(float(ret[j]))
            out[env_tasks[k]]["rand_vec"].append(rand_vecs[j].tolist())
            if usage is not None:
                out[env_tasks[k]]["usage"].append(usage[j])
    bar.close()
    # reference: the same envs stepped with random actions, one episode (their own RNG, not the agent's)
    rng = np.random.default_rng(seed)
    for smp in samplers:
        smp.env.reset()
    t0 = time.time()
    for _ in range(EPISODE_LEN):
        for smp in samplers:
            smp.env.step(rng.uniform(-1, 1, 4))
    raw = len(samplers) * EPISODE_LEN / (time.time() - t0)
    for smp in samplers:
        smp.env.close()  # frees the render contexts of --capture-video
    return {"tasks": out, "env_steps_per_second": steps / t_loop, "raw_env_steps_per_second": raw}


def summarize(per_task: dict) -> dict:
    tasks = {
        t: {
            "success_rate": float(np.mean(v["success"])),
            "mean_return": float(np.mean(v["returns"])),
            "episodes": len(v["success"]),
            "success": v["success"],
            "returns": v["returns"],
            "rand_vec": v["rand_vec"],
        }
        for t, v in per_task.items()
    }
    return {
        "tasks": tasks,
        "mean_success_rate": float(np.mean([v["success_rate"] for v in tasks.values()])),
        "mean_return": float(np.mean([v["mean_return"] for v in tasks.values()])),
    }


def load_agent(
    skill_path: str, policy_path: str, device, target_return=None, seed: int = 1, eval_prompt: str = "per-episode"
) -> tuple[SeqAgent, dict]:
    """Rebuild the deployable agent from the two checkpoints (used by finetune_ml45.py too)."""
    policy, policy_ck = load_policy(policy_path, device)
    skill_model = None
    if policy_ck["policy"] == "go-skill":
        skill_model, skill_ck = load_skill_model(skill_path, device)
        require_same_skill_set(policy_ck, policy_path, skill_ck["skill_set_id"], skill_path)
        if skill_ck.get("stage") != "enhance":
            print(f"warning: {skill_path} is the skill model before enhancement (stage {skill_ck.get('stage')!r})")
        policy_ck = dict(policy_ck, skill_compute=skill_ck.get("compute"))  # for results.json's "compute"
    return SeqAgent(
        policy=policy,
        policy_ck=policy_ck,
        skill_model=skill_model,
        target_return=target_return,
        device=device,
        seed=seed,
        eval_prompt=eval_prompt,
    ), policy_ck


def compute_of(policy_ck: dict) -> dict:
    """results.json's `compute`: the training records (precision, threads, torch) of the policy and skill-model
    checkpoints of a `load_agent` pair (None: not recorded)."""
    return {"policy": policy_ck.get("compute"), "skill_model": policy_ck.get("skill_compute")}


def evaluate_and_write(agent, policy_ck: dict, tasks: list[str], args, extra: dict, out_dir: str) -> dict:
    recorder = None
    if getattr(args, "capture_video", False):
        recorder = VideoRecorder(out_dir, args.video_episodes, args.video_size, args.video_every)
    t_start = time.time()
    raw = run_episodes(
        agent=agent,
        tasks=tasks,
        episodes_per_task=args.episodes_per_task,
        benchmark_seed=policy_ck["benchmark_seed"],
        envs_per_task=args.envs_per_task,
        seed=args.seed,
        goals=args.goals,
        recorder=recorder,
    )
    if recorder is not None:
        for path in recorder.write():
            print(f"wrote {path}")
        print(f"evaluation with --capture-video: {time.time() - t_start:.0f}s")
    res = summarize(raw["tasks"])
    res.update(
        {"args": asdict(args), **extra},  # the evaluating script's args (official_parity.py: its own)
        format_version=RESULTS_VERSION,
        seed=args.seed,
        benchmark_seed=policy_ck["benchmark_seed"],
        policy=policy_ck["policy"],
        goals=args.goals,
        compute=compute_of(policy_ck),
        env_steps_per_second=raw["env_steps_per_second"],
        raw_env_steps_per_second=raw["raw_env_steps_per_second"],
    )
    write_json(res, os.path.join(out_dir, "results.json"))
    table = markdown_table(res)
    write_text(table + "\n", os.path.join(out_dir, "results.md"))
    if any(v["usage"] for v in raw["tasks"].values()):  # task x skill usage while acting (Figure 7 right)
        labels = torch.cat([torch.stack(raw["tasks"][t]["usage"]) for t in tasks])
        task_of = torch.cat([torch.full((len(raw["tasks"][t]["usage"]),), i) for i, t in enumerate(tasks)])
        skill_distribution_outputs(
            labels=labels,
            task_of_ep=task_of[:, None].expand_as(labels)[:, 0],
            tasks=tasks,
            M=agent.skill.M,
            out_dir=out_dir,
            name="skill_usage_eval",
        )
    print(table)
    print(
        f"env steps/s: {raw['env_steps_per_second']:.0f} with the agent, {raw['raw_env_steps_per_second']:.0f} "
        f"with random actions on the same envs ({raw['env_steps_per_second'] / raw['raw_env_steps_per_second']:.0%})"
    )
    return res


def main(args: Args) -> None:
    ensure_writable(args.output_dir)
    if args.plot or args.aggregate:  # reporting, not evaluation: scripts/report.py (kept here for old commands)
        report(args.aggregate, args.plot, [], args.output_dir)
        return
    require_counts(("--episodes-per-task", args.episodes_per_task), ("--envs-per-task", args.envs_per_task))
    if args.capture_video:
        require_counts(("--video-episodes", args.video_episodes), ("--video-every", args.video_every))
        require(args.video_size >= 32, "--video-size", args.video_size, "at least 32 pixels")
        require(
            args.video_episodes <= min(args.envs_per_task, args.episodes_per_task),
            "--video-episodes",
            args.video_episodes,
            f"at most --envs-per-task {args.envs_per_task} and --episodes-per-task {args.episodes_per_task}",
        )
        check_rendering()
    torch.manual_seed(args.seed)
    device = pick_device(args.cuda)
    print(device_line(device, "fp32"))
    agent, policy_ck = load_agent(
        args.skill_checkpoint, args.policy_checkpoint, device, args.target_return, args.seed, args.eval_prompt
    )
    tasks = resolve_tasks(args.tasks) if args.tasks else policy_ck["tasks"]
    agent.reset(tasks)  # fails early, with one line, on a task the policy has no prompt for
    evaluate_and_write(
        agent=agent,
        policy_ck=policy_ck,
        tasks=tasks,
        args=args,
        extra={
            "skill_checkpoint": args.skill_checkpoint if policy_ck["policy"] == "go-skill" else None,
            "policy_checkpoint": args.policy_checkpoint,
        },
        out_dir=args.output_dir,
    )


if __name__ == "__main__":
    cli(main, Args)
