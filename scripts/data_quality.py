"""How mixed is a dataset? Per task: the quality splits' success and the progression along collection order.

For data that should look like a SAC replay (near-random first, expert at the end), per task:
    episodes
    Near-Optimal success   every episode (success at any step), as the stages' --data-quality near-optimal
    Sub-Optimal success    the first half in collection order (--data-quality sub-optimal)
    tail successes         successful episodes among the last 20 % in collection order (the expert tail)
    return per fifth       mean episode return of each fifth of the episodes in collection order
    rises                  whether those five means rise strictly, fifth after fifth
    weakest step           the smallest rise from one fifth to the next, in standard errors of the difference
                           (below ~2 it is a tie within the episodes' spread, not a trend either way)
    rises by quarters      the same test on quarters
and the mean over tasks. Writes <data-dir>/data_quality.{json,md} and prints the table.

Run:  python scripts/data_quality.py --data-dir data/mixed --tasks mt10
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from goskill_env import resolve_tasks  # noqa: E402
from goskill_utils import cli, load_datasets, quality_split, write_json, write_text  # noqa: E402

TAIL = 0.2  # the expert tail: the last 20 % of the episodes


@dataclass
class Args:
    data_dir: str = "data"
    """the folder of `<task>.npz` files to measure (output goes there too)"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train, ml45-test) or a comma list of task names"""


def progression(ret: np.ndarray, parts: int) -> tuple[list[float], bool, float | None]:
    """Mean return of `parts` equal slices in collection order, whether they rise strictly, and the weakest
    step (next - previous) over its standard error. Fewer than 2 episodes per slice: nothing to measure."""
    if len(ret) < 2 * parts:
        return [], False, None
    chunks = np.array_split(ret, parts)
    means = np.array([c.mean() for c in chunks])
    se2 = np.array([c.var(ddof=1) / len(c) for c in chunks])
    z = np.diff(means) / np.sqrt(np.maximum(se2[1:] + se2[:-1], 1e-12))
    return means.tolist(), bool(np.all(np.diff(means) > 0)), float(z.min())


def task_quality(d: dict) -> dict:
    """The measured properties of one task's episodes (in collection order, as the loader returns them)."""
    ret, succ = d["rewards"].sum(1, dtype=np.float64), d["success"].any(1)
    n = len(ret)
    fifths, rises, weakest = progression(ret, 5)
    quarters, rises_quarters, _ = progression(ret, 4)
    n_tail = max(1, int(round(TAIL * n)))
    return {
        "episodes": n,
        "near_optimal_success": float(succ.mean()),
        "sub_optimal_success": float(quality_split(d, "sub-optimal")["success"].any(1).mean()),
        "tail_episodes": n_tail,
        "tail_successes": int(succ[-n_tail:].sum()),
        "return_fifths": fifths,
        "rises": rises,
        "weakest_step_se": weakest,
        "return_quarters": quarters,
        "rises_quarters": rises_quarters,
    }


def markdown(rows: dict[str, dict], mean: dict) -> str:
    head = "| task | episodes | Near-Optimal success | Sub-Optimal success | successes in last 20 % "
    head += "| mean return per fifth of collection order | rises | weakest step (s.e.) | rises by quarters |\n"
    head += "|---|---|---|---|---|---|---|---|---|\n"
    yes = lambda v: v if isinstance(v, str) else ("yes" if v else "**no**")  # noqa: E731
    lines = []
    for t, r in [*rows.items(), ("**mean**", mean)]:
        fifths = " / ".join(f"{v:.0f}" for v in r["return_fifths"])
        weakest = "-" if r["weakest_step_se"] is None else f"{r['weakest_step_se']:.1f}"
        lines.append(
            f"| {t} | {r['episodes']} | {r['near_optimal_success']:.3f} | {r['sub_optimal_success']:.3f} "
            f"| {r['tail_successes']:g} of {r['tail_episodes']:g} | {fifths} | {yes(r['rises'])} "
            f"| {weakest} | {yes(r['rises_quarters'])} |"
        )
    return head + "\n".join(lines) + "\n"


def main(args: Args) -> None:
    tasks = resolve_tasks(args.tasks)
    data = load_datasets(args.data_dir, tasks)
    rows = {t: task_quality(d) for t, d in data.items()}
    avg = lambda key: float(np.mean([r[key] for r in rows.values()]))  # noqa: E731
    mean = {
        "episodes": sum(r["episodes"] for r in rows.values()),
        "near_optimal_success": avg("near_optimal_success"),
        "sub_optimal_success": avg("sub_optimal_success"),
        "tail_episodes": avg("tail_episodes"),
        "tail_successes": avg("tail_successes"),
        "min_tail_successes": min(r["tail_successes"] for r in rows.values()),
        "return_fifths": np.mean([r["return_fifths"] for r in rows.values() if r["return_fifths"]] or [[]], 0).tolist(),
        "rises": f"{sum(r['rises'] for r in rows.values())} of {len(rows)} tasks",
        "weakest_step_se": min(
            (r["weakest_step_se"] for r in rows.values() if r["weakest_step_se"] is not None), default=None
        ),
        "rises_quarters": f"{sum(r['rises_quarters'] for r in rows.values())} of {len(rows)} tasks",
    }
    meta = next(iter(data.values()))["metadata"]
    out = {"data_dir": args.data_dir, "args": asdict(args), "collection_args": meta.get("args"), "tasks": rows}
    out["mean"] = mean
    table = markdown(rows, mean)
    write_json(out, os.path.join(args.data_dir, "data_quality.json"))
    write_text(table, os.path.join(args.data_dir, "data_quality.md"))
    print(table, end="")
    print(f"wrote {os.path.join(args.data_dir, 'data_quality.json')} and data_quality.md")


if __name__ == "__main__":
    cli(main, Args)
