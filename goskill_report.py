"""Reporting shared by the stages and scripts: not the algorithm. Tables, heatmaps and summaries that a stage
prints or writes besides its model, and the summaries of several runs.

- skills: the task x skill usage table and heatmap (paper Figure 7; `skill_distribution_outputs`, written by
  extract_skills.py after labelling and by evaluate.py while acting), the per-skill decoder
  error (`skill_eval_sets`, `per_skill_mse`, `extraction_stats`) and its table (`print_skill_table`);
- one evaluation: the per-task results table (`markdown_table`);
- datasets: the data picture and split tables collect_sac.py prints after every collection (`summarize_datasets`),
  and the quality measures of scripts/data_quality.py (`task_quality`, `data_quality`);
- several runs (scripts/report.py, `evaluate.py --aggregate / --plot`): mean +- std over seeds (`aggregate`), the
  Figure 5 chart and tables (`plot_comparison`), the Figure 8 transfer curves (`transfer_curves`), Figure 7's data
  against deployment skill usage (`skill_usage_comparison`); `report` runs one.
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from goskill_utils import (
    EPISODE_LEN,
    GoSkillError,
    atomic_write,
    dataset_summary,
    ensure_writable,
    quality_split,
    write_json,
    write_text,
)


# ----------------------------------------------------------------------------------------------
# Skills: the task x skill distribution (Figure 7), the per-skill table
# ----------------------------------------------------------------------------------------------
def skill_distribution_outputs(
    labels: torch.Tensor,
    task_of_ep: torch.Tensor,
    tasks: list[str],
    M: int,
    out_dir: str,
    name: str,
    writer=None,
    step: int = 0,
) -> dict:
    """Task x skill usage table (paper Figure 7): JSON + heatmap PNG (+ TensorBoard figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = np.zeros((len(tasks), M), np.int64)
    lab = labels.numpy()
    for i in range(len(tasks)):
        counts[i] = np.bincount(lab[task_of_ep.cpu().numpy() == i].ravel(), minlength=M)[:M]
    frac = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    table = {"tasks": tasks, "n_skills": M, "counts": counts.tolist(), "fraction": frac.round(5).tolist()}
    write_json(table, os.path.join(out_dir, f"{name}.json"))
    fig, ax = plt.subplots(figsize=(0.45 * M + 2.5, 0.3 * len(tasks) + 1.5))
    im = ax.imshow(frac, cmap="viridis", aspect="auto", vmin=0)
    ax.set_xticks(range(M))
    ax.set_yticks(range(len(tasks)), [t.removesuffix("-v3") for t in tasks], fontsize=7)
    ax.set_xlabel("skill")
    ax.set_title(name.replace("_", " "))
    fig.colorbar(im, ax=ax, label="fraction of task's windows")
    fig.tight_layout()
    atomic_write(os.path.join(out_dir, f"{name}.png"), lambda f: fig.savefig(f, format="png", dpi=120))
    if writer is not None:
        writer.add_figure(f"charts/{name}", fig, step)
    plt.close(fig)
    return table


def skill_eval_sets(index: tuple, per_skill: int = 256, seed: int = 12345) -> dict:
    """Up to `per_skill` fixed windows (episodes, starts) of each skill class of a class-sorted window index
    (extract_skills.build_skill_index), on its device: the per-skill decoder error's windows."""
    sorted_ep, sorted_t, classes, counts, offsets = index
    gen = torch.Generator(device=sorted_ep.device)
    gen.manual_seed(seed)
    sets = {}
    for c, n, o in zip(classes.tolist(), counts.tolist(), offsets.tolist()):
        pos = o + torch.randperm(n, generator=gen, device=sorted_ep.device)[:per_skill]
        sets[c] = (sorted_ep[pos], sorted_t[pos])
    return sets


def per_skill_mse(model, data, eval_sets: dict, amp, mse) -> dict:
    """A skill model's decoder error `mse(prediction, actions)` [B] on the fixed windows of each skill class
    (skill_eval_sets), dropout off."""
    model.eval()
    out = {}
    with torch.no_grad(), amp:
        for k, (ep, t) in eval_sets.items():
            o, a = data.windows(ep, t, model.H)
            out[k] = float(mse(model(o, a, 0.0)[0], a).mean())
    model.train()
    return out


def extraction_stats(index: tuple, mse_per_skill: dict) -> dict:
    """skill_stats.json after extraction: the codes in use, windows per code, per-skill decoder MSE."""
    classes, counts = index[2], index[3]
    return {
        "codes_in_use": len(classes),
        "windows_per_code": dict(zip(map(str, classes.tolist()), counts.tolist())),
        "mse_per_skill_after_extraction": {str(k): v for k, v in mse_per_skill.items()},
    }


def print_skill_table(stats: dict) -> None:
    print("\n| skill | windows | MSE after extraction | MSE after enhancement |\n|---|---|---|---|")
    for k in sorted(map(int, stats["windows_per_code"])):
        w, x, e = (
            stats[key][str(k)]
            for key in ("windows_per_code", "mse_per_skill_after_extraction", "mse_per_skill_after_enhancement")
        )
        print(f"| {k} | {w} | {x:.4f} | {e:.4f} |")


# ----------------------------------------------------------------------------------------------
# One evaluation
# ----------------------------------------------------------------------------------------------
def markdown_table(res: dict) -> str:
    lines = ["| task | success rate | mean return | episodes |", "|---|---|---|---|"]
    for t, v in res["tasks"].items():
        if "success_rate_std" in v:
            lines.append(
                f"| {t} | {v['success_rate']:.3f} ± {v['success_rate_std']:.3f} | "
                f"{v['mean_return']:.1f} ± {v['mean_return_std']:.1f} | {v['episodes']} |"
            )
        else:
            lines.append(f"| {t} | {v['success_rate']:.3f} | {v['mean_return']:.1f} | {v['episodes']} |")
    if "mean_success_rate_std" in res:
        lines.append(
            f"| **mean** | **{res['mean_success_rate']:.3f} ± {res['mean_success_rate_std']:.3f}** | "
            f"**{res['mean_return']:.1f} ± {res['mean_return_std']:.1f}** | |"
        )
    else:
        lines.append(f"| **mean** | **{res['mean_success_rate']:.3f}** | **{res['mean_return']:.1f}** | |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Datasets: quality measures and the picture collect_sac.py prints
# ----------------------------------------------------------------------------------------------
TAIL = 0.2  # the expert tail: the last 20 % of the episodes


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


def mean_quality(rows: dict[str, dict]) -> dict:
    """The mean (or the count, the minimum) over tasks of `task_quality`'s measures."""
    avg = lambda key: float(np.mean([r[key] for r in rows.values()]))  # noqa: E731
    return {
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


def quality_table(rows: dict[str, dict], mean: dict) -> str:
    """data_quality.md: one row per task (`task_quality`) and the mean over tasks (`mean_quality`)."""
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


def plot_datasets(data: dict[str, dict], path: str) -> None:
    """One panel per task: episode return (left axis) and success (right axis, a running mean over 10
    episodes) against collection order, with the Sub-Optimal | Near-Optimal boundary (the first half
    of the episodes is Sub-Optimal). Written atomically as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(5, len(data))
    rows = -(-len(data) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False, sharey=True)
    for ax, (task, d) in zip(axes.flat, data.items()):
        ret, succ = d["rewards"].sum(1), d["success"].any(1).astype(float)
        n = len(ret)
        ax.plot(np.arange(n), ret, lw=0.8, color="tab:blue")
        ax.set_ylim(0, EPISODE_LEN * 10)
        ax.axvline(max(1, n // 2) - 0.5, color="k", ls="--", lw=0.8)
        ax.set_title(f"{task} (success {succ[-max(1, n // 10) :].mean():.2f} at the end)", fontsize=8)
        ax2 = ax.twinx()
        w = min(10, n)
        ax2.plot(np.arange(w - 1, n), np.convolve(succ, np.ones(w) / w, mode="valid"), color="tab:orange", lw=1)
        ax2.set_ylim(-0.02, 1.02)
        ax2.tick_params(labelsize=6)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(data) :]:
        ax.axis("off")
    fig.supxlabel("episode (collection order); dashed: end of Sub-Optimal", fontsize=8)
    fig.supylabel("return (blue); success, running mean of 10 (orange)", fontsize=8)
    fig.tight_layout(rect=(0.015, 0.0, 1.0, 1.0))  # room for the shared y label
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def summarize_datasets(data: dict[str, dict], data_dir: str) -> None:
    """The data picture (`<data-dir>/data_overview.png`) and two Markdown tables: each quality split,
    and the first vs the last 20 episodes of collection (how far the behaviour policy got)."""
    plot_path = os.path.join(data_dir, "data_overview.png")
    plot_datasets(data, plot_path)
    print(f"wrote {plot_path}")
    print("\n| task | split | episodes | transitions | mean return | success rate |\n|---|---|---|---|---|---|")
    for quality in ("near-optimal", "sub-optimal"):
        rows = {t: dataset_summary(quality_split(d, quality)) for t, d in data.items()}
        for t, r in rows.items():
            print(
                f"| {t} | {quality} | {r['episodes']} | {r['transitions']} | {r['mean_return']:.1f} "
                f"| {r['success_rate']:.3f} |"
            )
        print(
            f"| **mean** | {quality} | {sum(r['episodes'] for r in rows.values())} | "
            f"{sum(r['transitions'] for r in rows.values())} | "
            f"{np.mean([r['mean_return'] for r in rows.values()]):.1f} | "
            f"{np.mean([r['success_rate'] for r in rows.values()]):.3f} |"
        )
    print(
        "\n| task | return, first 20 episodes | success, first 20 | return, last 20 | success, last 20 |"
        "\n|---|---|---|---|---|"
    )
    for t, d in data.items():
        ret, succ = d["rewards"].sum(1), d["success"].any(1)
        print(
            f"| {t} | {ret[:20].mean():.0f} | {succ[:20].mean():.2f} | {ret[-20:].mean():.0f} "
            f"| {succ[-20:].mean():.2f} |"
        )


# ----------------------------------------------------------------------------------------------
# Several runs: mean +- std over seeds, the comparison chart, the transfer curves
# ----------------------------------------------------------------------------------------------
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
    if len(names) > 1:  # fp32 on two CPU models gave other digits too (docs/results.md): say so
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
    where recorded ("AMD EPYC (AVX512)": two fp32 AMD EPYCs gave other digits, docs/results.md); []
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


def usage_fractions(p: str, name: str) -> tuple[list[str], np.ndarray]:
    """(tasks, fraction [tasks, M]) of a skill_distribution_outputs file `name`.json, each row over its counts."""
    try:
        with open(p) as f:
            d = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise GoSkillError(f"{p}: unreadable skill usage file ({type(e).__name__}: {e})") from None
    for key in ("tasks", "counts"):
        if not isinstance(d, dict) or not isinstance(d.get(key), list):
            raise GoSkillError(f"{p}: key '{key}': expected a list (not a {name}.json of a task x skill table)")
    counts = np.asarray(d["counts"], np.float64)
    if counts.shape[:1] != (len(d["tasks"]),) or counts.ndim != 2:
        raise GoSkillError(f"{p}: key 'counts': expected one row of skill counts per task")
    return d["tasks"], counts / np.maximum(counts.sum(1, keepdims=True), 1)


def effective_skills(f: np.ndarray) -> np.ndarray:
    """exp(entropy) of each row of a fraction table: the number of equally used skills it amounts to."""
    return np.exp(-(f * np.log(np.where(f > 0, f, 1))).sum(1))


def skill_usage_comparison(paths: list[str], out_dir: str) -> dict:
    """Figure 7 as numbers, from pairs (extract_skills.py's skill_distribution.json, evaluate.py's
    skill_usage_eval.json), one pair per run. Per task: the total variation distance between the data's skill
    histogram (every window) and deployment's (every decision), 0.5 * sum_z |p_data(z) - p_eval(z)|; the
    effective number of skills (exp entropy) of each; and the share of deployment's decisions on skills that hold
    under 1 % of the task's windows in the data. -> skill_usage.{json,md}: per task the mean over the runs, and the
    mean over tasks as mean +- std over the runs."""
    if not paths or len(paths) % 2:
        raise GoSkillError("--skill-usage takes pairs: <run>/skill_distribution.json <results>/skill_usage_eval.json")
    keys = ("tv", "skills_data", "skills_eval", "rare_in_data")
    runs = []
    for data_path, eval_path in zip(paths[::2], paths[1::2]):
        tasks, p = usage_fractions(data_path, "skill_distribution")
        eval_tasks, q = usage_fractions(eval_path, "skill_usage_eval")
        if eval_tasks != tasks or q.shape != p.shape:
            raise GoSkillError(f"{eval_path}: keys 'tasks' / 'counts': expected the tasks and skills of {data_path}")
        values = (0.5 * np.abs(p - q).sum(1), effective_skills(p), effective_skills(q), (q * (p < 0.01)).sum(1))
        runs.append(dict(zip(keys, values)))
    res = {
        "tasks": tasks,
        "pairs": [list(x) for x in zip(paths[::2], paths[1::2])],
        "per_task": {k: np.mean([r[k] for r in runs], 0).round(4).tolist() for k in keys},
        "mean": {k: float(np.mean([r[k].mean() for r in runs])) for k in keys},
        "std": {k: float(np.std([r[k].mean() for r in runs])) for k in keys},
    }
    head = "TV(data, deployment) | skills in the data | skills at deployment | decisions on skills < 1 % of the data"
    lines = [f"| task | {head} |", "|---|---|---|---|---|"]
    for i, t in enumerate(tasks):
        lines.append(f"| {t} | " + " | ".join(f"{res['per_task'][k][i]:.2f}" for k in keys) + " |")
    overall = " | ".join(f"{res['mean'][k]:.2f} +- {res['std'][k]:.2f}" for k in keys)
    lines.append(f"| mean over tasks ({len(runs)} run{'s' * (len(runs) > 1)}) | {overall} |")
    write_json(res, os.path.join(out_dir, "skill_usage.json"))
    write_text("\n".join(lines) + "\n", os.path.join(out_dir, "skill_usage.md"))
    print("\n".join(lines))
    return res


def report(
    aggregate_paths: list[str], plot_paths: list[str], transfer_paths: list[str], output_dir: str,
    usage_paths: list[str] = (),
) -> None:  # fmt: skip
    """scripts/report.py (and `evaluate.py --aggregate / --plot`): exactly one of the four summaries."""
    if sum(map(bool, (aggregate_paths, plot_paths, transfer_paths, usage_paths))) != 1:
        raise GoSkillError("give one of --aggregate FILES, --plot FILES, --transfer FILES or --skill-usage FILES")
    ensure_writable(output_dir)
    if usage_paths:
        skill_usage_comparison(list(usage_paths), output_dir)
        return
    if transfer_paths:
        transfer_curves(transfer_paths, output_dir)
        return
    if plot_paths:
        plot_comparison(plot_paths, os.path.join(output_dir, "comparison.png"))
        return
    res = aggregate(aggregate_paths)
    write_json(res, os.path.join(output_dir, "results.json"))
    write_text(markdown_table(res) + "\n", os.path.join(output_dir, "results.md"))
    print(markdown_table(res))
