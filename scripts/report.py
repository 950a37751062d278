"""Summaries of evaluate.py's results: mean +- std over training seeds, and the comparison of methods.

Reads:  results.json files of evaluate.py (one per training seed, or aggregates).
Writes: --aggregate: `<output-dir>/results.{json,md}`, the mean and (population) std over the given runs, per
        task and overall (the paper reports 5 seeds); --plot: `<output-dir>/comparison.png` (paper Figure 5:
        bars of mean success and return with std error bars, one group per data quality), `comparison.md`
        (the numbers behind the bars, with the seed count) and `comparison_tasks.md` (success per task);
        --transfer: `<output-dir>/transfer_curves.{png,md}`, finetune_ml45.py's curves as mean +- std bands;
        --skill-usage: `<output-dir>/skill_usage.{json,md}`, the data's skill usage against deployment's per task
        (paper Figure 7 as numbers).

Run:  python scripts/report.py --aggregate s1/results.json s2/results.json s3/results.json --output-dir agg
      python scripts/report.py --plot results/*/*/results.json --output-dir results
      python scripts/report.py --transfer bench/transfer/*/s*/curve.json --output-dir bench/transfer
      python scripts/report.py --skill-usage bench/ck/near-optimal/go-skill/s1/skill_distribution.json \
          bench/results/near-optimal/go-skill/s1/skill_usage_eval.json --output-dir bench/usage
      (a --plot file's label is its path: `<quality>/<method>/results.json`; a --transfer file's: `<label>/s<seed>/`)
`evaluate.py --aggregate / --plot` are the same commands.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from goskill_report import (  # noqa: E402,F401 (re-exported: the summaries live in goskill_report.py)
    aggregate,
    comparison_table,
    per_task_table,
    plot_comparison,
    read_results,
    report,
    run_device_names,
    run_precision,
    skill_usage_comparison,
    transfer_curves,
)
from goskill_utils import cli  # noqa: E402


@dataclass
class Args:
    aggregate: list[str] = field(default_factory=list)
    """combine these results.json files (one per training seed) into mean +- std"""
    plot: list[str] = field(default_factory=list)
    """bar chart (like Figure 5) of `<quality>/<method>/results.json` files -> comparison.png"""
    transfer: list[str] = field(default_factory=list)
    """finetune_ml45.py curves `<label>/s<seed>/curve.json` -> transfer_curves.{png,md} (paper Figure 8: mean +- std
    over the seeds of each label, success and return against fine-tuning iterations)"""
    skill_usage: list[str] = field(default_factory=list)
    """pairs `<run>/skill_distribution.json <results>/skill_usage_eval.json`, one per run -> skill_usage.{json,md}
    (paper Figure 7 as numbers: per task the total variation distance between the data's and deployment's skill
    histograms, each one's effective number of skills, deployment's share on skills under 1 % of the data)"""
    output_dir: str = "results"
    """folder for the summary files"""


def main(args: Args) -> None:
    report(args.aggregate, args.plot, args.transfer, args.output_dir, args.skill_usage)


if __name__ == "__main__":
    cli(main, Args)
