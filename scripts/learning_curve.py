"""Learning curves: success and return along training, on fresh positions, for any method.

A run folder written with `--snapshot-every N` holds `policy_<k>.pt` after every N policy iterations
(`train_policy.py`) and, for GO-Skill, `skills_enhance_<k>.pt` after every N enhancement iterations
(`extract_skills.py`). Each snapshot is deployed by evaluate.py's agent and evaluation loop on fresh random
positions from the evaluation seed stream (`evaluate.run_episodes` with `--seed`, never the data's
positions), `--episodes-per-task` per task. Iterations are counted the paper's way (App. B): GO-Skill's
point k is t_e + k (extraction, then k iterations of one policy step plus one decoder step: the policy
`policy_<k>.pt` with the decoder `skills_enhance_<k>.pt`); a flat baseline's point k is k.

    python scripts/learning_curve.py --run-dir bench/ck/near-optimal/go-skill/s1 --method go-skill
    python scripts/learning_curve.py --plot a/curve.json b/curve.json --output-dir docs

Writes `<run-dir>/curve.json` (updated after every point: a re-run evaluates only the missing points), or
with --plot a figure `learning_curves.png` and a table `learning_curves.md` of the given curves.
"""

from __future__ import annotations

import glob
import os
import re
import sys
from dataclasses import asdict, dataclass, field

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

from evaluate import compute_of, load_agent, run_episodes, summarize  # noqa: E402
from goskill_utils import (  # noqa: E402
    GoSkillError,
    cli,
    ensure_writable,
    load_checkpoint,
    require_counts,
    write_json,
    write_text,
)

CURVE_VERSION = 1


@dataclass
class Args:
    run_dir: str | None = None
    """a run folder with `policy_<k>.pt` snapshots (and `skills_enhance_<k>.pt` for GO-Skill)"""
    method: str = "go-skill"
    """the curve's label (e.g. go-skill, bc, filtered-bc, prompt-dt)"""
    episodes_per_task: int = 10
    """evaluation episodes per task and point, each on a fresh random position"""
    envs_per_task: int = 10
    """env instances per task stepped together (as evaluate.py)"""
    seed: int = 1
    """evaluation seed: the positions and prompt draws of `evaluate.py --seed`"""
    plot: list[str] = field(default_factory=list)
    """curve.json files to draw together instead of evaluating"""
    output_dir: str = "results"
    """--plot: folder for learning_curves.png and learning_curves.md"""


def snapshots(run_dir: str) -> list[int]:
    """The k of every `policy_<k>.pt` in the folder, ascending."""
    ks = [int(m.group(1)) for p in glob.glob(os.path.join(run_dir, "policy_*.pt"))
          if (m := re.fullmatch(r"policy_(\d+)\.pt", os.path.basename(p)))]  # fmt: skip
    return sorted(ks)


def evaluate_point(run_dir: str, k: int, args: Args) -> tuple[dict, dict]:
    """Deploy snapshot k on fresh positions -> one curve point, and the pair's training records (`compute`)."""
    policy_path = os.path.join(run_dir, f"policy_{k}.pt")
    policy_ck = load_checkpoint(policy_path, "policy")
    skill_path, offset = None, 0
    if policy_ck["policy"] == "go-skill":
        skill_path = os.path.join(run_dir, f"skills_enhance_{k}.pt")
        if not os.path.exists(skill_path):
            raise GoSkillError(
                f"{skill_path}: not found: the decoder after {k} enhancement iterations, to pair with {policy_path} "
                "(run extract_skills.py with the same --snapshot-every as train_policy.py)"
            )
        offset = load_checkpoint(skill_path, "skill_model")["args"]["extract_iters"]  # t_e
    torch.manual_seed(args.seed)
    agent, policy_ck = load_agent(skill_path, policy_path, "cpu", seed=args.seed)
    agent.reset(policy_ck["tasks"])  # as evaluate.py's early check: the same prompt draws as `evaluate.py --seed`
    raw = run_episodes(
        agent, policy_ck["tasks"], args.episodes_per_task, policy_ck["benchmark_seed"], args.envs_per_task,
        args.seed, progress=False,
    )  # fmt: skip
    res = summarize(raw["tasks"])
    point = {
        "iteration": offset + k,
        "policy_iteration": k,
        "success": res["mean_success_rate"],
        "return": res["mean_return"],
        "success_per_task": {t: v["success_rate"] for t, v in res["tasks"].items()},
    }
    return point, compute_of(policy_ck)


def curve_labels(curves: list[dict]) -> list[tuple[str, list]]:
    """(label, points) per curve: "method (split)", and where two curves share that (the same method at two
    budgets), each with its last iteration too: "go-skill (near-optimal, to 20000)"."""
    keys = [(c["method"], c["data_quality"]) for c in curves]
    out = []
    for (method, quality), c in zip(keys, curves):
        last = max((q["iteration"] for q in c["points"]), default=0)
        budget = f", to {last}" if keys.count((method, quality)) > 1 else ""
        out.append((f"{method} ({quality}{budget})", c["points"]))
    return out


def plot_curves(paths: list[str], out_dir: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    raw = [read_curve(p) for p in paths]
    curves = curve_labels(raw)
    splits = sorted({c["data_quality"] for c in raw})  # one row of panels per data split
    fig, axes = plt.subplots(len(splits), 2, figsize=(11, 4 * len(splits)), squeeze=False)
    methods = list(dict.fromkeys(c["method"] for c in raw))  # one colour per method in both rows
    seen: list = []  # a method's second curve in a row (another budget) is dashed
    for c, (label, pts) in zip(raw, curves):
        row = axes[splits.index(c["data_quality"])]
        style = dict(color=f"C{methods.index(c['method']) % 10}", marker="o", ms=3, label=label,
                     ls="--" if (c["method"], c["data_quality"]) in seen else "-")  # fmt: skip
        seen.append((c["method"], c["data_quality"]))
        x = [q["iteration"] for q in pts]
        row[0].plot(x, [q["success"] for q in pts], **style)
        row[1].plot(x, [q["return"] for q in pts], **style)
    for split, row in zip(splits, axes):
        for ax, name in zip(row, ("mean success rate", "mean return")):
            ax.set_xlabel("iterations (GO-Skill: extraction, then policy + decoder)")
            ax.set_ylabel(f"{name} ({split})")
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "learning_curves.png"), dpi=120)
    # one column per iteration any curve has (GO-Skill's points start after extraction); blank where a curve has none
    its = sorted({q["iteration"] for _, pts in curves for q in pts})
    rows = ["| success at iteration | " + " | ".join(str(i) for i in its) + " |", "|---|" + "---|" * len(its)]
    for label, pts in curves:
        at = {q["iteration"]: f"{q['success']:.3f}" for q in pts}
        rows.append(f"| {label} | " + " | ".join(at.get(i, "") for i in its) + " |")
    write_text("\n".join(rows) + "\n", os.path.join(out_dir, "learning_curves.md"))
    print("\n".join(rows))


def read_curve(path: str) -> dict:
    import json

    try:
        with open(path) as f:
            c = json.load(f)
    except (OSError, ValueError) as e:
        raise GoSkillError(f"{path}: unreadable curve ({type(e).__name__})") from None
    if not isinstance(c, dict) or c.get("format_version") != CURVE_VERSION or not isinstance(c.get("points"), list):
        raise GoSkillError(f"{path}: field 'format_version'/'points': expected a curve.json of learning_curve.py")
    return c


def main(args: Args) -> None:
    if args.plot:
        ensure_writable(args.output_dir)
        plot_curves(args.plot, args.output_dir)
        return
    if not args.run_dir or not os.path.isdir(args.run_dir):
        raise GoSkillError(f"--run-dir {args.run_dir}: expected a run folder with policy_<k>.pt snapshots")
    require_counts(("--episodes-per-task", args.episodes_per_task), ("--envs-per-task", args.envs_per_task))
    ks = snapshots(args.run_dir)
    if not ks:
        raise GoSkillError(f"{args.run_dir}: no policy_<k>.pt (train with --snapshot-every N)")
    out = os.path.join(args.run_dir, "curve.json")
    setting = {"episodes_per_task": args.episodes_per_task, "seed": args.seed}
    curve = read_curve(out) if os.path.exists(out) else None
    if curve is None or {k: curve["args"][k] for k in setting} != setting:
        curve = None
    first = load_checkpoint(os.path.join(args.run_dir, f"policy_{ks[0]}.pt"), "policy")
    if curve is None:
        curve = {"format_version": CURVE_VERSION, "method": args.method, "args": asdict(args), "points": [],
                 "policy": first["policy"], "data_quality": first["data_quality"],
                 "benchmark_seed": first["benchmark_seed"], "training_seed": first["args"]["seed"]}  # fmt: skip
    done = {q["policy_iteration"] for q in curve["points"]}
    for k in ks:
        if k in done:
            continue
        point, compute = evaluate_point(args.run_dir, k, args)
        curve.setdefault("compute", compute)  # every snapshot of a run has the same records
        curve["points"] = sorted([*curve["points"], point], key=lambda q: q["policy_iteration"])
        write_json(curve, out)
        it, succ, ret = point["iteration"], point["success"], point["return"]
        print(f"{args.method} iteration {it}: success {succ:.3f}, return {ret:.0f}")
    print(f"wrote {out}")


if __name__ == "__main__":
    cli(main, Args)
