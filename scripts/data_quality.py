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

from goskill_env import resolve_tasks  # noqa: E402
from goskill_report import (  # noqa: E402,F401 (re-exported: the measures live in goskill_report.py)
    TAIL,
    mean_quality,
    plot_datasets,
    progression,
    quality_table,
    summarize_datasets,
    task_quality,
)
from goskill_utils import cli, load_datasets, write_json, write_text  # noqa: E402


@dataclass
class Args:
    data_dir: str = "data"
    """the folder of `<task>.npz` files to measure (output goes there too)"""
    tasks: str = "mt10"
    """a named set (mt10, mt30, mt50, ml45-train, ml45-test) or a comma list of task names"""


def main(args: Args) -> None:
    tasks = resolve_tasks(args.tasks)
    data = load_datasets(args.data_dir, tasks)
    rows = {t: task_quality(d) for t, d in data.items()}
    mean = mean_quality(rows)
    meta = next(iter(data.values()))["metadata"]
    out = {"data_dir": args.data_dir, "args": asdict(args), "collection_args": meta.get("args"), "tasks": rows}
    out["mean"] = mean
    table = quality_table(rows, mean)
    write_json(out, os.path.join(args.data_dir, "data_quality.json"))
    write_text(table, os.path.join(args.data_dir, "data_quality.md"))
    print(table, end="")
    print(f"wrote {os.path.join(args.data_dir, 'data_quality.json')} and data_quality.md")


if __name__ == "__main__":
    cli(main, Args)
