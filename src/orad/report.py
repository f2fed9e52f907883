"""`orad report STORE --out DIR`: the paper's tables and figures, regenerated from a results store alone.

Methods are (algorithm, defense, training attack); a task is a dataset; runs are seeds. For each method and
each evaluation (clean, or an attack at an eps), the normalized scores form a (seeds, datasets) matrix, which
stats.py aggregates (IQM, mean, median with 95% stratified-bootstrap CIs).

Lambda selection, as the paper does: for each method and dataset the lambda with the best mean score under
attack (all attacks and eps of the store, clean excluded) is kept. This is optimistic (the same evaluations
choose and report); `select="first-seed"` offers a held-out alternative: lambda is chosen on seed 0's
scores and seed 0 is then left out of the reported matrix.

Written: table1.md / table1.tex (IQM per method under clean and each attack, with % change against clean),
per_task.md (mean and std per dataset and method), aggregate.png (IQM with CIs per method and evaluation),
and summary.json (every number in the tables).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from orad import fileio, stats
from orad.errors import ConfigError
from orad.experiments.store import Store

TITLES = {"td3bc": "TD3+BC", "cql": "CQL", "bcq": "BCQ"}


def _method(config: dict) -> str:
    title = TITLES.get(config["algo"], config["algo"])
    if config["defense"] == "none":
        return title
    return f"{title} + {config['defense']} defense ({config['training_attack']})"


def _evaluation_name(attack: str, eps: float) -> str:
    return "clean" if attack == "clean" else f"{attack}@{eps:g}"


def collect(store_path: str | Path, select: str = "paper") -> tuple[dict, list[str], list[str]]:
    """{method: {evaluation: {dataset: {seed: score}}}} after lambda selection; the evaluations; the datasets."""
    if select not in ("paper", "first-seed"):
        raise ConfigError(f"unknown lambda selection {select!r}; valid: paper, first-seed")
    if not Path(store_path).is_file():
        raise ConfigError(f"{store_path}: no such results store")
    store = Store(store_path)
    runs = {r["key"]: json.loads(r["config"]) for r in store.runs() if r["status"] == "done"}
    # scores[method][dataset][lam][evaluation][seed]
    scores: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(lambda: defaultdict(dict))))
    evaluations = []
    for row in store.evals():
        config = runs.get(row["run_key"])
        if config is None:
            continue
        name = _evaluation_name(row["attack"], row["eps"])
        if name not in evaluations:
            evaluations.append(name)
        scores[_method(config)][config["dataset"]][config["lam"]][name][config["seed"]] = row["normalized_mean"]
    store.close()
    if not scores:
        raise ConfigError(f"{store_path}: no finished runs with evaluations yet")
    evaluations.sort(key=lambda n: (n != "clean", n))
    attacked = [n for n in evaluations if n != "clean"]

    chosen: dict = defaultdict(dict)
    for method, by_dataset in scores.items():
        for dataset, by_lam in by_dataset.items():
            def merit(lam):
                rows = by_lam[lam]
                names = attacked or evaluations
                seeds = [0] if select == "first-seed" else None
                values = [v for n in names for s, v in rows.get(n, {}).items() if seeds is None or s in seeds]
                return np.mean(values) if values else -np.inf

            best = max(by_lam, key=merit)
            kept = by_lam[best]
            if select == "first-seed":
                kept = {n: {s: v for s, v in seeds.items() if s != 0} for n, seeds in kept.items()}
            chosen[method][dataset] = {"lam": best, "scores": kept}
    datasets = sorted({d for by_dataset in chosen.values() for d in by_dataset})
    return chosen, evaluations, datasets


def _matrix(by_dataset: dict, evaluation: str, datasets: list[str]) -> np.ndarray | None:
    """(seeds, datasets) scores, or None when any dataset lacks this evaluation."""
    columns = []
    for dataset in datasets:
        seeds = by_dataset.get(dataset, {}).get("scores", {}).get(evaluation)
        if not seeds:
            return None
        columns.append([seeds[s] for s in sorted(seeds)])
    runs = min(len(c) for c in columns)
    return np.array([c[:runs] for c in columns]).T


def write_report(store_path: str | Path, out: str | Path, select: str = "paper", reps: int = 10_000) -> Path:
    chosen, evaluations, datasets = collect(store_path, select)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"datasets": datasets, "evaluations": evaluations, "lambda_selection": select, "methods": {}}
    for method, by_dataset in chosen.items():
        entry = {"lambda": {d: v["lam"] for d, v in by_dataset.items()}, "aggregate": {}, "per_task": {}}
        for evaluation in evaluations:
            matrix = _matrix(by_dataset, evaluation, datasets)
            if matrix is not None:
                estimate = stats.aggregate({method: matrix}, reps=reps)[method]
                entry["aggregate"][evaluation] = {m: e.as_dict() for m, e in estimate.items()}
            for dataset in datasets:
                seeds = by_dataset.get(dataset, {}).get("scores", {}).get(evaluation)
                if seeds:
                    values = np.array(list(seeds.values()))
                    entry["per_task"].setdefault(dataset, {})[evaluation] = {
                        "mean": float(values.mean()), "std": float(values.std()), "runs": len(values)}
        summary["methods"][method] = entry
    fileio.write_json(out / "summary.json", summary)
    (out / "table1.md").write_text(_table1(summary, markdown=True))
    (out / "table1.tex").write_text(_table1(summary, markdown=False))
    (out / "per_task.md").write_text(_per_task(summary))
    _figure(summary, out / "aggregate.png")
    return out


def _cell(entry: dict, evaluation: str) -> str:
    aggregate = entry["aggregate"].get(evaluation)
    if aggregate is None:
        return "-"
    iqm = aggregate["iqm"]
    text = f"{iqm['value']:.2f} [{iqm['low']:.2f}, {iqm['high']:.2f}]"
    clean = entry["aggregate"].get("clean")
    if evaluation != "clean" and clean and clean["iqm"]["value"]:
        text += f" ({100 * (iqm['value'] / clean['iqm']['value'] - 1):+.0f}%)"
    return text


def _table1(summary: dict, markdown: bool) -> str:
    evaluations = summary["evaluations"]
    rows = [[method] + [_cell(entry, e) for e in evaluations] for method, entry in summary["methods"].items()]
    header = ["method"] + evaluations
    caption = (f"IQM of normalized scores over {len(summary['datasets'])} dataset(s) "
               f"({', '.join(summary['datasets'])}) x seeds, 95% stratified-bootstrap CI, change against clean; "
               f"lambda selection: {summary['lambda_selection']}.")
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return caption + "\n\n" + "\n".join(lines) + "\n"
    escape = lambda s: s.replace("%", r"\%").replace("_", r"\_").replace("@", r"@")  # noqa: E731
    lines = [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{l" + "c" * len(evaluations) + "}", r"\toprule",
             " & ".join(escape(h) for h in header) + r" \\", r"\midrule"]
    lines += [" & ".join(escape(c) for c in r) + r" \\" for r in rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\caption{" + escape(caption) + "}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def _per_task(summary: dict) -> str:
    evaluations = summary["evaluations"]
    lines = ["Mean +- std of normalized scores over seeds, per dataset and method.", ""]
    for dataset in summary["datasets"]:
        lines += [f"### {dataset}", "", "| method | " + " | ".join(evaluations) + " |",
                  "|" + "---|" * (len(evaluations) + 1)]
        for method, entry in summary["methods"].items():
            cells = entry["per_task"].get(dataset, {})
            lines.append(f"| {method} | " + " | ".join(
                f"{cells[e]['mean']:.2f} +- {cells[e]['std']:.2f}" if e in cells else "-" for e in evaluations) + " |")
        lines.append("")
    return "\n".join(lines)


def _figure(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods, evaluations = list(summary["methods"]), summary["evaluations"]
    fig, ax = plt.subplots(figsize=(2 + 1.6 * len(evaluations), 1 + 0.5 * len(methods) * len(evaluations) / 2))
    width = 0.8 / max(len(methods), 1)
    for i, method in enumerate(methods):
        xs, values, errors = [], [], [[], []]
        for j, evaluation in enumerate(evaluations):
            iqm = summary["methods"][method]["aggregate"].get(evaluation, {}).get("iqm")
            if iqm:
                xs.append(j + i * width)
                values.append(iqm["value"])
                errors[0].append(iqm["value"] - iqm["low"])
                errors[1].append(iqm["high"] - iqm["value"])
        ax.bar(xs, values, width, yerr=errors, capsize=3, label=method)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(evaluations))], evaluations)
    ax.set_ylabel("IQM normalized score (95% CI)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
