"""Teacher-forced decoder error: how well does the skill decoder reproduce good actions, beside BC?

A diagnostic without drift (issue: the open-loop oracle of scripts/oracle_skills.py replays the data's skill
labels while the decoder's states drift away from the data's, so its failures mix decoder imprecision with
the drift). Here nothing is deployed: on the data's successful episodes, every window s_{t:t+H}, a_{t:t+H-1}
on the deployment grid t = 0, H, 2H, ... is fed to

    decoder         the skill decoder with the window's own code (frozen G + codebook, the training
                    labels, `extract_skills.label_skills`), teacher-forced: the recorded states, reached
                    goals z_{t,h} and previous actions a_{<h} of the window as its context (Eq. 7)
    decoder, other  the same with a code drawn uniformly from the other codes (control: if the error does not
                    rise, the decoder ignores its skill)
    BC              the behaviour-cloning MLP on the same states (its own normalisation)

and each prediction is compared with the recorded action: squared L2 over the action dims, mean over the
window's steps (Algorithm 1's L_MSE), then the mean over windows. Also by step h of the window. On
positions the data holds by construction: it measures fit, not generalisation.
Writes <output-dir>/decoder_error.{json,md}.

Run:  python scripts/decoder_error.py --skill-checkpoint checkpoints/skills.pt \\
          --bc-checkpoint bench/quick/s1/bc-ck/policy.pt --data-dir data --episodes-per-task 10
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass
from typing import Literal

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from extract_skills import label_skills, load_skill_model  # noqa: E402
from goskill_utils import (  # noqa: E402
    EPISODE_LEN,
    GoSkillError,
    cli,
    ensure_writable,
    latest_successful_episodes,
    load_datasets,
    require_counts,
    write_json,
    write_text,
)
from train_policy import load_policy  # noqa: E402


@dataclass
class Args:
    skill_checkpoint: str = "checkpoints/skills.pt"
    """the skill model whose decoder is measured (after enhancement)"""
    bc_checkpoint: str = "checkpoints/bc/policy.pt"
    """a `train_policy.py --policy bc` checkpoint trained on the same data"""
    data_dir: str = "data"
    """the datasets whose successful episodes are the reference"""
    tasks: str | None = None
    """comma list of tasks (default: the skill checkpoint's tasks)"""
    data_quality: Literal["near-optimal", "sub-optimal"] = "near-optimal"
    """near-optimal (every episode) or sub-optimal (the first half)"""
    episodes_per_task: int = 10
    """successful episodes per task, the latest in collection order first (fewer where the data has fewer)"""
    seed: int = 1
    """seed of the control's code draws"""
    output_dir: str = "results/decoder_error"
    """folder for decoder_error.json and decoder_error.md"""


@torch.no_grad()
def window_errors(skill, bc, bc_ck: dict, obs: torch.Tensor, act: torch.Tensor, gen: torch.Generator) -> dict:
    """obs [E, 501, S] raw, act [E, 500, A] -> per-step squared errors [W, H] of the decoder with the window's
    own code, with another code, and of BC, for the windows at t = 0, H, 2H, ... (t <= 500 - H)."""
    H = skill.H
    starts = torch.arange(0, EPISODE_LEN - H + 1, H)
    idx = label_skills(skill, obs, act, starts)[0].flatten()  # [E * W], the training labels
    t = starts[:, None] + torch.arange(H + 1)  # [W, H+1]
    obs_w = obs[:, t].flatten(0, 1)  # [E*W, H+1, S] raw
    act_w = act[:, t[:, :-1]].flatten(0, 1)  # [E*W, H, A]
    obs_n = skill.normalize(obs_w)
    reached = skill.goals(obs_n[:, :-1]) if skill.use_rg else None
    other = (idx + torch.randint(1, skill.M, idx.shape, generator=gen)) % skill.M  # never the own code
    out = {}
    for name, code in (("decoder", idx), ("decoder_other_code", other)):
        pred = skill.decode(skill.skill_embedding(code), reached, obs_n[:, :-1], act_w, code)  # [W, H, A]
        out[name] = (pred - act_w).pow(2).sum(-1)
    s_bc = (obs_w[:, :-1] - bc_ck["obs_mean"]) / bc_ck["obs_std"]
    out["bc"] = (bc((None, s_bc, None, None)) - act_w).pow(2).sum(-1)
    return out


def markdown(res: dict) -> str:
    rows = [
        "| task | windows | decoder MSE | decoder MSE, other code | BC MSE |",
        "|---|---|---|---|---|",
    ]
    for t, r in res["tasks"].items():
        rows.append(f"| {t} | {r['windows']} | {r['decoder']:.4f} | {r['decoder_other_code']:.4f} | {r['bc']:.4f} |")
    m = res["mean"]
    rows.append(f"| **mean** | | {m['decoder']:.4f} | {m['decoder_other_code']:.4f} | {m['bc']:.4f} |")
    return "\n".join(rows)


def main(args: Args) -> None:
    require_counts(("--episodes-per-task", args.episodes_per_task))
    ensure_writable(args.output_dir)
    skill, skill_ck = load_skill_model(args.skill_checkpoint)
    if not skill.use_vq:
        raise GoSkillError(f"{args.skill_checkpoint}: field 'model_args': expected discrete skills (a codebook)")
    bc, bc_ck = load_policy(args.bc_checkpoint)
    if bc_ck["policy"] != "bc":
        raise GoSkillError(f"{args.bc_checkpoint}: field 'policy': expected 'bc', found {bc_ck['policy']!r}")
    bc.eval()
    tasks = args.tasks.split(",") if args.tasks else skill_ck["tasks"]
    data = load_datasets(args.data_dir, tasks, args.data_quality)
    gen = torch.Generator().manual_seed(args.seed)
    keys = ("decoder", "decoder_other_code", "bc")
    res = {"tasks": {}, "args": asdict(args), "horizon": skill.H}
    for t in tasks:
        d = data[t]
        eps = latest_successful_episodes(d, args.episodes_per_task)
        if len(eps) == 0:
            print(f"{t}: no successful episode in {args.data_dir}/{t}.npz ({args.data_quality}); skipped")
            continue
        obs = torch.as_tensor(d["observations"][eps], dtype=torch.float32)
        act = torch.as_tensor(d["actions"][eps], dtype=torch.float32)
        err = window_errors(skill, bc, bc_ck, obs, act, gen)
        res["tasks"][t] = {
            "episodes": len(eps),
            "windows": int(err["decoder"].shape[0]),
            **{k: float(err[k].mean()) for k in keys},
            **{f"{k}_by_step": err[k].mean(0).tolist() for k in keys},
        }
        r = res["tasks"][t]
        print(f"{t}: decoder {r['decoder']:.4f}, other code {r['decoder_other_code']:.4f}, BC {r['bc']:.4f}")
    if not res["tasks"]:
        raise GoSkillError(f"{args.data_dir}: no task has a successful episode")
    res["mean"] = {k: float(np.mean([r[k] for r in res["tasks"].values()])) for k in keys}
    write_json(res, os.path.join(args.output_dir, "decoder_error.json"))
    table = markdown(res)
    write_text(table + "\n", os.path.join(args.output_dir, "decoder_error.md"))
    print(table)


if __name__ == "__main__":
    cli(main, Args)
