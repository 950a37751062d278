"""Summaries of evaluate.py's results: mean +- std over training seeds, and the comparison of methods.

Reads:  results.json files of evaluate.py (one per training seed, or aggregates).
Writes: --aggregate: `<output-dir>/results.{json,md}`, the mean and (population) std over the given runs, per
        task and overall (the paper reports 5 seeds); --plot: `<output-dir>/comparison.png` (paper Figure 5:
        bars of mean success and return with std error bars, one group per data quality), `comparison.md`
        (the numbers behind the bars, with the seed count) and `comparison_tasks.md` (success per task);
        --transfer: `<output-dir>/transfer_curves.{png,md}`, finetune_ml45.py's curves as mean +- std bands.

Run:  python scripts/report.py --aggregate s1/results.json s2/results.json s3/results.json --output-dir agg
      python scripts/report.py --plot results/*/*/results.json --output-dir results
      python scripts/report.py --transfer bench/transfer/*/s*/curve.json --output-dir bench/transfer
      (a --plot file's label is its path: `<quality>/<method>/results.json`; a --transfer file's: `<label>/s<seed>/`)
`evaluate.py --aggregate / --plot` are the same commands.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from evaluate import markdown_table  # noqa: E402
from goskill_utils import GoSkillError, atomic_write, cli, ensure_writable, write_json, write_text  # noqa: E402


@dataclass
class Args:
    aggregate: list[str] = field(default_factory=list)
    """combine these results.json files (one per training seed) into mean +- std"""
    plot: list[str] = field(default_factory=list)
    """bar chart (like Figure 5) of `<quality>/<method>/results.json` files -> comparison.png"""
    transfer: list[str] = field(default_factory=list)
    """finetune_ml45.py curves `<label>/s<seed>/curve.json` -> transfer_curves.{png,md} (paper Figure 8: mean +- std
    over the seeds of each label, success and return against fine-tuning iterations)"""
    output_dir: str = "results"
    """folder for the summary files"""


def aggregate(paths: list[str]) -> dict:
    """Mean +- std over results.json files of different training seeds (the paper reports 5)."""
    runs = [read_results(p) for p in paths]
    tasks = list(runs[0]["tasks"])
    for p, r in zip(paths, runs):
        if set(r["tasks"]) != set(tasks):
            raise GoSkillError(
                f"{p}: key 'tasks': expected the tasks of {paths[0]} ({', '.join(tasks)}), "
                f"found {', '.join(r['tasks'])}"
            )
    precision = {p: run_precision(r) for p, r in zip(paths, runs)}
    kinds = sorted({v for v in precision.values() if v is not None})
    if len(kinds) > 1:  # bf16 and fp32 CPUs give other digits for the same command: one mean per kind
        raise GoSkillError(
            "key 'compute.precision': expected one training precision across the runs, found "
            + "; ".join(f"{k}: {', '.join(p for p, v in precision.items() if v == k)}" for k in kinds)
        )
    names = sorted({n for r in runs for n in run_device_names(r)})
    if len(names) > 1:  # fp32 on two CPU models gave other digits too (docs/results.md, 2026-12-23): say so
        print(f"warning: the runs were trained on {len(names)} device models ({'; '.join(names)}): the mean mixes them")
    out = {"tasks": {}, "runs": paths, "precision": kinds[0] if kinds else None, "device_names": names}
    for t in tasks:
        sr = [r["tasks"][t]["success_rate"] for r in runs]
        mr = [r["tasks"][t]["mean_return"] for r in runs]
        out["tasks"][t] = {
            "success_rate": float(np.mean(sr)),
            "success_rate_std": float(np.std(sr)),
            "mean_return": float(np.mean(mr)),
            "mean_return_std": float(np.std(mr)),
            "episodes": sum(r["tasks"][t]["episodes"] for r in runs),
        }
    for key in ("mean_success_rate", "mean_return"):
        vals = [r[key] for r in runs]
        out[key], out[f"{key}_std"] = float(np.mean(vals)), float(np.std(vals))
    return out


def run_precision(r: dict) -> str | None:
    """The training precision of one results.json (an aggregate's own key; a run's from its checkpoints' compute
    records, "bf16+fp32" if its skill model and policy differ); None for results written before the record."""
    if "runs" in r:
        return r.get("precision")
    found = sorted({c["precision"] for c in (r.get("compute") or {}).values() if c})
    return "+".join(found) or None


def run_device_names(r: dict) -> list[str]:
    """The device models a results.json's training ran on (an aggregate's own key), each with its CPU kernel level
    where recorded ("AMD EPYC (AVX512)": two fp32 AMD EPYCs gave other digits, docs/results.md 2026-12-24); []
    before the record."""
    if "runs" in r:
        return r.get("device_names") or []
    records = [c for c in (r.get("compute") or {}).values() if c and c.get("device_name")]
    return sorted(
        {c["device_name"] + (f" ({c['cpu_capability']})" if c.get("cpu_capability") else "") for c in records}
    )


def read_results(p: str) -> dict:
    """One results.json of evaluate.py (a run or an aggregate), checked for the keys the summaries use."""
    try:
        with open(p) as f:
            r = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise GoSkillError(f"{p}: unreadable results file ({type(e).__name__}: {e})") from None
    for key in ("tasks", "mean_success_rate", "mean_return"):
        if not isinstance(r, dict) or key not in r:
            raise GoSkillError(f"{p}: key '{key}': missing (not a results.json of evaluate.py)")
    for t, v in r["tasks"].items() if isinstance(r["tasks"], dict) else [("", None)]:
        for key in ("success_rate", "mean_return", "episodes"):
            if not isinstance(v, dict) or not isinstance(v.get(key), (int, float)):
                raise GoSkillError(f"{p}: key 'tasks.{t}.{key}': expected a number (not a results.json of evaluate.py)")
    return r


def plot_comparison(paths: list[str], out_png: str) -> None:
    """Bars with error bars of mean success rate and return (paper Figure 5). Each file's label is
    its folder path: `<quality>/<method>/results.json` (aggregated with --aggregate, or one seed).
    Writes `comparison.png` and the same numbers as a table, `comparison.md`, next to it, and the success
    rate of every task, `comparison_tasks.md`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict = {}
    for p in paths:
        r = read_results(p)
        method, quality = (
            os.path.basename(os.path.dirname(os.path.abspath(p))),
            os.path.basename(os.path.dirname(os.path.dirname(os.path.abspath(p)))),
        )
        groups.setdefault(quality, {})[method] = r
    methods = sorted({m for g in groups.values() for m in g})
    fig, axes = plt.subplots(1, 2, figsize=(4 + 1.2 * len(groups) * len(methods), 3.5))
    for ax, key, label in zip(axes, ("mean_success_rate", "mean_return"), ("success rate", "return (500 steps)")):
        width = 0.8 / max(1, len(methods))
        for j, m in enumerate(methods):
            xs = [i + j * width for i, q in enumerate(groups) if m in groups[q]]
            ys = [groups[q][m][key] for q in groups if m in groups[q]]
            es = [groups[q][m].get(f"{key}_std", 0.0) for q in groups if m in groups[q]]
            ax.bar(xs, ys, width, yerr=es, capsize=3, label=m)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(groups))], list(groups))
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    atomic_write(out_png, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    print(f"wrote {out_png}")
    table = comparison_table(groups)
    write_text(table + "\n", os.path.join(os.path.dirname(out_png), "comparison.md"))
    print(table)
    write_text(per_task_table(groups) + "\n", os.path.join(os.path.dirname(out_png), "comparison_tasks.md"))


def comparison_table(groups: dict) -> str:
    """The numbers behind the bars: one row per method, one column pair per data quality."""
    qualities = list(groups)
    methods = sorted({m for g in groups.values() for m in g})
    head = "| method | " + " | ".join(f"{q} success | {q} return" for q in qualities) + " | seeds |"
    lines = [head, "|---" * (2 * len(qualities) + 2) + "|"]
    for m in methods:
        cells, seeds = [], set()
        for q in qualities:
            r = groups[q].get(m)
            if r is None:
                cells += ["", ""]
                continue
            seeds.add(len(r.get("runs", [None])))  # an aggregated file lists its runs; a single run is 1
            cells += [
                f"{r['mean_success_rate']:.3f} ± {r.get('mean_success_rate_std', 0.0):.3f}",
                f"{r['mean_return']:.0f} ± {r.get('mean_return_std', 0.0):.0f}",
            ]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {'/'.join(map(str, sorted(seeds)))} |")
    return "\n".join(lines)


def per_task_table(groups: dict) -> str:
    """Success rate per task (rows) for every data quality and method (columns), mean +- std over seeds."""
    columns = [(q, m) for q in groups for m in sorted(groups[q])]
    tasks = list(dict.fromkeys(t for q, m in columns for t in groups[q][m]["tasks"]))
    lines = ["| task | " + " | ".join(f"{m} {q}" for q, m in columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for t in tasks:
        cells = []
        for q, m in columns:
            v = groups[q][m]["tasks"].get(t)
            cells.append("" if v is None else f"{v['success_rate']:.2f} ± {v.get('success_rate_std', 0.0):.2f}")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def transfer_curves(paths: list[str], out_dir: str) -> None:
    """Figure 8: mean +- std over seeds of finetune_ml45.py's curve.json files, grouped by `<label>/s<seed>/`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list] = {}
    for p in paths:
        try:
            with open(p) as f:
                c = json.load(f)["curve"]
            its = [q["iteration"] for q in c]
            vals = [(q["mean_success_rate"], q["mean_return"]) for q in c]
        except (OSError, ValueError, KeyError, TypeError) as e:
            what = f"expected a curve.json of finetune_ml45.py ({type(e).__name__})"
            raise GoSkillError(f"{p}: key 'curve': {what}") from None
        label = os.path.basename(os.path.dirname(os.path.dirname(os.path.abspath(p))))
        groups.setdefault(label, []).append((p, its, np.array(vals)))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    rows = []
    for label, runs in groups.items():
        its = runs[0][1]
        for p, other, _ in runs[1:]:
            if other != its:
                raise GoSkillError(f"{p}: key 'curve': iterations {other}, expected {its} (those of {runs[0][0]})")
        v = np.stack([r[2] for r in runs])  # [seeds, points, (success, return)]
        mean, std = v.mean(0), v.std(0)
        for j, ax in enumerate(axes):
            ax.plot(its, mean[:, j], marker="o", ms=3, label=f"{label} ({len(runs)} seeds)")
            ax.fill_between(its, mean[:, j] - std[:, j], mean[:, j] + std[:, j], alpha=0.2)
        rows.append((label, len(runs), its, mean, std))
    for ax, name in zip(axes, ("mean success rate", "mean return")):
        ax.set_xlabel("fine-tuning iterations")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    atomic_write(os.path.join(out_dir, "transfer_curves.png"), lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    its = rows[0][2]
    lines = ["| run | seeds | " + " | ".join(f"success at {i}" for i in its) + " | return at the end |",
             "|---|---|" + "---|" * (len(its) + 1)]  # fmt: skip
    for label, n, it, mean, std in rows:
        cells = [f"{m:.3f} ± {sd:.3f}" for m, sd in zip(mean[:, 0], std[:, 0])] if it == its else ["-"] * len(its)
        lines.append(f"| {label} | {n} | " + " | ".join(cells) + f" | {mean[-1, 1]:.0f} ± {std[-1, 1]:.0f} |")
    write_text("\n".join(lines) + "\n", os.path.join(out_dir, "transfer_curves.md"))
    print("\n".join(lines))


def main(args: Args) -> None:
    if sum(map(bool, (args.aggregate, args.plot, args.transfer))) != 1:
        raise GoSkillError("give one of --aggregate FILES, --plot FILES or --transfer FILES")
    ensure_writable(args.output_dir)
    if args.transfer:
        transfer_curves(args.transfer, args.output_dir)
        return
    if args.plot:
        plot_comparison(args.plot, os.path.join(args.output_dir, "comparison.png"))
        return
    res = aggregate(args.aggregate)
    write_json(res, os.path.join(args.output_dir, "results.json"))
    write_text(markdown_table(res) + "\n", os.path.join(args.output_dir, "results.md"))
    print(markdown_table(res))


if __name__ == "__main__":
    cli(main, Args)
