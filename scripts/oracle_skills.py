"""Oracle skills: is a GO-Skill failure the skill decoder's or the skill policy's?

A diagnostic, not an evaluation (it runs on positions the data holds). For each task it takes the data's
successful episodes (the latest in collection order first, i.e. the least noisy), and replays each position
from its stored `rand_vec` three ways:

    data     the episode as recorded (its return; success by selection)
    oracle   the deployed agent of evaluate.py with its skill policy replaced by the data's own labels:
             at decision T the skill of the data's window s_{T:T+H} (frozen G + codebook, the same labelling
             as train_policy.py, `extract_skills.label_skills`); the decoder acts in between as in Sec. 3.3.
             The skill sequence is open-loop (it is the data's), the actions are closed-loop (the decoder's).
    policy   the unmodified agent (skill policy + decoder) on the same positions

If the oracle succeeds where the policy fails, the skills and the decoder can do the task and the
high-level policy picks the wrong skills; if the oracle fails too, the decoder (or the skill set) is the
weak part. Caveat: the oracle is confounded by drift. Its skill sequence is the data's, open-loop, so once
the decoder's states leave the data's, later labels belong to states the agent is not in; an oracle failure
mixes decoder imprecision with that drift. scripts/decoder_error.py measures the decoder without drift
(teacher-forced, each window's own code, beside BC on the same states).
Writes <output-dir>/oracle_skills.{json,md}.

Run:  python scripts/oracle_skills.py --skill-checkpoint checkpoints/skills.pt \\
          --policy-checkpoint checkpoints/policy.pt --data-dir data --episodes-per-task 10
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Literal

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from evaluate import SeqAgent, load_agent  # noqa: E402
from extract_skills import label_skills  # noqa: E402
from goskill_env import make_task_env, replay_reset  # noqa: E402
from goskill_utils import (  # noqa: E402
    EPISODE_LEN,
    GoSkillError,
    cli,
    ensure_writable,
    latest_successful_episodes,
    load_datasets,
    require_counts,
    require_stored_positions,
    write_json,
    write_text,
)


@dataclass
class Args:
    skill_checkpoint: str = "checkpoints/skills.pt"
    """the final skill model (after enhancement)"""
    policy_checkpoint: str = "checkpoints/policy.pt"
    """the GO-Skill policy trained on that skill model"""
    data_dir: str = "data"
    """the datasets whose episodes are replayed"""
    tasks: str | None = None
    """comma list of tasks (default: the policy checkpoint's tasks)"""
    data_quality: Literal["near-optimal", "sub-optimal"] = "near-optimal"
    """near-optimal (every episode) or sub-optimal (the first half)"""
    episodes_per_task: int = 10
    """successful data episodes replayed per task (fewer where the data has fewer)"""
    seed: int = 1
    """the policy's prompt draws, as evaluate.py --seed"""
    output_dir: str = "results/oracle_skills"
    """folder for oracle_skills.json and oracle_skills.md"""


class OracleSkills(SeqAgent):
    """The deployed agent with the skill policy replaced by given labels: decision n of env j is
    `labels[j, n]` (no policy call); everything else, the decoder included, is SeqAgent's."""

    labels: torch.Tensor  # [N envs, decisions], set before each reset

    def decide(self, s_n: torch.Tensor) -> torch.Tensor:
        idx = self.labels[:, len(self.decisions)].to(self.device)
        self.decisions.append(idx)
        self.idx = idx
        return self.skill.skill_embedding(idx)


def run_on_positions(agent, task: str, rand_vecs: np.ndarray, benchmark_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One 500-step episode per stored position, all envs stepped together -> (success [N], return [N])."""
    envs = [make_task_env(task, benchmark_seed) for _ in rand_vecs]
    obs = np.stack([replay_reset(env, goals, rv) for (env, goals), rv in zip(envs, rand_vecs)])
    agent.reset([task] * len(envs))
    success, ret = np.zeros(len(envs), bool), np.zeros(len(envs))
    for _ in range(EPISODE_LEN):
        actions = agent.act(obs)
        rew = np.zeros(len(envs))
        for j, (env, _) in enumerate(envs):
            obs[j], rew[j], _, _, info = env.step(actions[j])
            success[j] |= info["success"] > 0
        ret += rew
        agent.observe(rew)
    for env, _ in envs:
        env.close()
    return success, ret


def markdown(res: dict) -> str:
    rows = [
        "| task | episodes | data return | oracle success | oracle return | policy success | policy return |",
        "|---|---|---|---|---|---|---|",
    ]
    for t, r in res["tasks"].items():
        rows.append(
            f"| {t} | {r['episodes']} | {r['data_return']:.0f} | {r['oracle_success']:.2f} | {r['oracle_return']:.0f} "
            f"| {r['policy_success']:.2f} | {r['policy_return']:.0f} |"
        )
    m = res["mean"]
    rows.append(
        f"| **mean** | | {m['data_return']:.0f} | {m['oracle_success']:.3f} | {m['oracle_return']:.0f} "
        f"| {m['policy_success']:.3f} | {m['policy_return']:.0f} |"
    )
    return "\n".join(rows)


def main(args: Args) -> None:
    require_counts(("--episodes-per-task", args.episodes_per_task))
    ensure_writable(args.output_dir)
    torch.manual_seed(args.seed)
    agent, policy_ck = load_agent(args.skill_checkpoint, args.policy_checkpoint, "cpu", seed=args.seed)
    if policy_ck["policy"] != "go-skill" or not agent.skill.use_vq:
        raise GoSkillError(
            f"{args.policy_checkpoint}: field 'policy': expected a GO-Skill policy over discrete skills, found "
            f"{policy_ck['policy']!r}" + ("" if policy_ck["policy"] != "go-skill" else " on continuous skills")
        )
    oracle = OracleSkills(agent.policy, policy_ck, agent.skill, seed=args.seed)
    tasks = args.tasks.split(",") if args.tasks else policy_ck["tasks"]
    require_stored_positions(args.data_dir, tasks)  # every episode is replayed from its stored position
    data = load_datasets(args.data_dir, tasks, args.data_quality, policy_ck["benchmark_seed"])
    H = agent.skill.H
    decisions = torch.arange(0, EPISODE_LEN, H)  # the decision points T = 0, H, 2H, ... of a 500-step episode
    res = {"tasks": {}, "args": vars(args), "benchmark_seed": policy_ck["benchmark_seed"], "horizon": H}
    for t in tasks:
        d = data[t]
        eps = latest_successful_episodes(d, args.episodes_per_task)
        if len(eps) == 0:
            print(f"{t}: no successful episode in {args.data_dir}/{t}.npz ({args.data_quality}); skipped")
            continue
        obs, act = torch.as_tensor(d["observations"][eps]), torch.as_tensor(d["actions"][eps])
        last = EPISODE_LEN - H  # a window needs H steps after its start: the last decision reuses the last window
        oracle.labels = label_skills(agent.skill, obs, act, decisions.clamp_max(last))[0]
        o_succ, o_ret = run_on_positions(oracle, t, d["rand_vec"][eps], policy_ck["benchmark_seed"])
        o_skills = oracle.skill_usage()
        p_succ, p_ret = run_on_positions(agent, t, d["rand_vec"][eps], policy_ck["benchmark_seed"])
        res["tasks"][t] = {
            "episodes": len(eps),
            "episode_index": eps.tolist(),
            "rand_vec": d["rand_vec"][eps].tolist(),
            "data_return": float(d["rewards"][eps].sum(1).mean()),
            "oracle_labels": oracle.labels.tolist(),
            "oracle_skills": o_skills.tolist(),  # the skills the oracle agent acted with (== oracle_labels)
            "oracle_success": float(o_succ.mean()),
            "oracle_return": float(o_ret.mean()),
            "policy_success": float(p_succ.mean()),
            "policy_return": float(p_ret.mean()),
            "policy_skills": agent.skill_usage().tolist(),
        }
        r = res["tasks"][t]
        print(f"{t}: oracle {r['oracle_success']:.2f}, policy {r['policy_success']:.2f} ({len(eps)} positions)")
    if not res["tasks"]:
        raise GoSkillError(f"{args.data_dir}: no task has a successful episode to replay")
    keys = ("data_return", "oracle_success", "oracle_return", "policy_success", "policy_return")
    res["mean"] = {k: float(np.mean([r[k] for r in res["tasks"].values()])) for k in keys}
    write_json(res, os.path.join(args.output_dir, "oracle_skills.json"))
    table = markdown(res)
    write_text(table + "\n", os.path.join(args.output_dir, "oracle_skills.md"))
    print(table)


if __name__ == "__main__":
    cli(main, Args)
