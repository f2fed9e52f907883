"""The report's PNG figures, drawn from the numbers of report.py's summary and report_data's matrices (matplotlib, no display needed).

Each function draws one figure and writes nothing when the store holds nothing to draw (e.g. no learning
curves recorded, a single radius), so a report never contains an empty plot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orad import stats


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, note: str = "", bottom: float = 0.0) -> None:
    """Write the figure with `note` (the protocol the numbers were made with) as a footer."""
    import textwrap

    lines = textwrap.wrap(note, width=int(fig.get_figwidth() * 17)) if note else []
    margin = 0.012 * len(lines) * 10 / max(fig.get_figheight(), 1.0)
    if lines:
        fig.text(0.005, 0.005, "\n".join(lines), fontsize=5.5, va="bottom", ha="left", color="0.3")
    fig.tight_layout(rect=(0, bottom + margin, 1, 1))
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)


def aggregate(summary: dict, evaluations: list[str], path: Path, note: str = "") -> None:
    """Rows: dataset types and overall; columns: IQM, mean, median; bars per evaluation and method, with CIs."""
    groups, methods = summary["aggregate"]["groups"], summary["aggregate"]["methods"]
    if not methods or not groups:
        return
    plt = _pyplot()
    fig, axes = plt.subplots(len(groups), len(stats.METRICS), squeeze=False,
                             figsize=(4.2 * len(stats.METRICS), 2.6 * len(groups) + 0.6))
    width = 0.8 / len(methods)
    for row, (group, by_method) in enumerate(groups.items()):
        for col, metric in enumerate(stats.METRICS):
            ax = axes[row][col]
            for i, method in enumerate(methods):
                xs, values, low, high = [], [], [], []
                for j, evaluation in enumerate(evaluations):
                    estimate = by_method[method].get(evaluation, {}).get(metric)
                    if estimate:
                        xs.append(j + i * width)
                        values.append(estimate["value"])
                        low.append(estimate["value"] - estimate["low"])
                        high.append(estimate["high"] - estimate["value"])
                ax.bar(xs, values, width, yerr=[low, high], capsize=2, label=method)
            ax.set_xticks([j + 0.4 - width / 2 for j in range(len(evaluations))], evaluations, rotation=30,
                          fontsize=7)
            ax.set_title(f"{group}: {metric}", fontsize=9)
    axes[0][0].set_ylabel("normalized score (95% CI)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(methods), 3), fontsize=7,
               bbox_to_anchor=(0.5, 0.03 if note else 0.0))
    _save(fig, path, note, bottom=0.06 + 0.02 * (len(methods) // 3))


def robustness(summary: dict, path: Path, note: str = "") -> None:
    """One panel per attack: overall IQM against eps (0 = clean) per method, with its 95% CI band."""
    attacks = list(dict.fromkeys(a for curves in summary["robustness"].values() for a in curves))
    if not attacks:
        return
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(attacks), squeeze=False, figsize=(3.6 * len(attacks), 3.4), sharey=True)
    for ax, attack in zip(axes[0], attacks):
        for method, curves in summary["robustness"].items():
            points = [p for p in curves.get(attack, []) if "iqm" in p]
            if not points:
                continue
            eps = [p["eps"] for p in points]
            ax.plot(eps, [p["iqm"]["value"] for p in points], marker="o", label=method)
            ax.fill_between(eps, [p["iqm"]["low"] for p in points], [p["iqm"]["high"] for p in points], alpha=0.2)
        ax.set_title(attack, fontsize=9)
        ax.set_xlabel("eps (normalized observation units)")
    axes[0][0].set_ylabel("IQM normalized score, all datasets")
    axes[0][-1].legend(fontsize=7)
    _save(fig, path, note)


def profiles(matrices: dict, path: Path, reps: int, note: str = "") -> None:
    """Performance profiles over all datasets, one panel per entry of `matrices` (panel -> method -> (runs,
    datasets) scores: clean, and attacked with each attack at the table eps a task)."""
    if not matrices:
        return
    every = np.concatenate([m.ravel() for by_method in matrices.values() for m in by_method.values()])
    thresholds = np.linspace(min(0.0, every.min()), max(every.max(), 1.0), 60)
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(matrices), squeeze=False, figsize=(4.4 * len(matrices), 3.4), sharey=True)
    for ax, (panel, by_method) in zip(axes[0], matrices.items()):
        for method, (profile, ci) in stats.performance_profile(by_method, thresholds, reps=reps).items():
            ax.plot(thresholds, profile, label=method)
            ax.fill_between(thresholds, ci[0], ci[1], alpha=0.2)
        ax.set_title(panel, fontsize=9)
        ax.set_xlabel("normalized score tau")
    axes[0][0].set_ylabel("fraction of runs with score > tau")
    axes[0][-1].legend(fontsize=7)
    _save(fig, path, note)


def training_cost(summary: dict, path: Path, note: str = "") -> None:
    """Hours per 500k training steps per method (mean +- std over runs), the paper's unit."""
    costs = summary["training_cost"]
    if not costs:
        return
    plt = _pyplot()
    methods = list(costs)
    machines = list(dict.fromkeys(k for m in methods for k in costs[m]["machines"]))  # one bar colour each
    width = 0.8 / len(machines)
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(methods), 3.6 + 0.25 * len(machines)))
    for i, where in enumerate(machines):
        have = [j for j, m in enumerate(methods) if where in costs[m]["machines"]]
        ax.bar([j - 0.4 + width * (i + 0.5) for j in have],
               [costs[methods[j]]["machines"][where]["hours_per_500k"] for j in have], width,
               yerr=[costs[methods[j]]["machines"][where]["hours_per_500k_std"] for j in have], capsize=3,
               color="tab:gray" if len(machines) == 1 else None, label=where)
    if len(machines) > 1:  # the speeds of different machines are not one method's spread
        ax.legend(fontsize=6, loc="upper left")
    ax.set_xticks(range(len(methods)), methods, rotation=25, ha="right", fontsize=7)
    ax.set_ylabel("hours per 500k steps")
    _save(fig, path, note)


def learning_curves(data, path: Path, note: str = "") -> None:
    """Clean normalized score against training step: one panel per dataset, mean +- std over seeds."""
    curves: dict = {}
    for dataset in data.datasets:
        for method, by_dataset in data.cells.items():
            cell = by_dataset.get(dataset)
            series = [r["curve"] for r in cell.runs.values() if r.get("curve")] if cell else []
            if series:
                curves.setdefault(dataset, {})[method] = series
    if not curves:
        return
    plt = _pyplot()
    columns = min(3, len(curves))
    rows = -(-len(curves) // columns)
    fig, axes = plt.subplots(rows, columns, squeeze=False, figsize=(4.2 * columns, 3.0 * rows + 0.4))
    for ax, (dataset, by_method) in zip(axes.ravel(), curves.items()):
        for method, series in by_method.items():
            length = min(len(s) for s in series)
            steps = np.array([p[0] for p in series[0][:length]])
            scores = np.array([[p[2] for p in s[:length]] for s in series])
            mean, std = scores.mean(axis=0), scores.std(axis=0)
            ax.plot(steps, mean, label=method)
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(dataset, fontsize=9)
        ax.set_xlabel("gradient step")
    for ax in axes.ravel()[len(curves):]:
        ax.set_visible(False)
    axes[0][0].set_ylabel("clean normalized score")
    axes[0][0].legend(fontsize=7)
    _save(fig, path, note)
