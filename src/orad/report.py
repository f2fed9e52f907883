"""`orad report STORE --out DIR`: the paper's tables and figures, regenerated from a results store alone.

Methods are (algorithm, defense, training attack); a task is a dataset; runs are seeds. For each method and
each evaluation (clean, or an attack at an eps) the normalized scores form a (seeds, datasets) matrix, which
stats.py aggregates (IQM, mean, median with 95% stratified-bootstrap CIs). A method's dataset enters the
report only when every run of it in the store is done: a store a sweep is still filling shows finished cells
at their full seed count, and every caption names the cells left out with runs done so far. Where a finished
sweep gave a method's datasets different seed counts, an aggregate over several keeps each one's lowest seeds up
to the fewest (a (seeds, datasets) matrix), and the caption names those methods.

Which datasets are aggregated: the paper compares the three algorithms on walker2d only (Table 1) and TD3+BC's
defenses on all nine datasets (its Figure 2). So Table 1 aggregates every method over the datasets that all
methods share (leaving out, and naming, a method the store still has runs of to finish: it would shrink the table
to the datasets done so far), and the aggregate figure compares the methods that cover every dataset of the store, per
dataset type (expert, medium-replay, ...) and overall. Table 1 and the aggregate figure show one radius, the
"table eps" (the paper's 0.05 when the store has it, else the smallest); the robustness curves show them all.

Lambda selection, as the paper does: for each method and dataset the lambda with the best mean score under
attack (all attacks and eps of the store, clean excluded) is kept. This is optimistic (the same evaluations
choose and report); `select="first-seed"` offers a held-out alternative: lambda is chosen on seed 0's
scores and seed 0 is then left out of what is reported. `select="fixed"` with `lam` reports every defense at
one lambda fixed in advance (a preset with one weight and a sensitivity panel beside it: the panel must not
choose the weight of the tables). lambda.md shows every lambda the store holds, whatever the selection.

Written:
    table1.md / table1.tex   IQM [95% CI] per method under clean and each attack (% change against clean); a
                             method with runs still to finish is left out and named
    aggregate.md / .png      IQM, mean and median with CIs per dataset type and overall
    per_task.md              mean +- std over seeds per dataset and method
    robustness.png           IQM against eps per attack (eps 0 = clean), with CI bands
    profiles.png             performance profiles (fraction of runs above each score), clean and attacked
    improvement.md           probability that each defense beats its undefended algorithm, clean and attacked;
                             per dataset, the IQM difference defended - undefended with its 95% CI; per dataset
                             and attack, the effect over seeds (Bonferroni-corrected over the attacks) against
                             the paper's appendix
    algorithms.md            each undefended algorithm (IQL, CQL, BCQ) against undefended TD3+BC per dataset and
                             pooled: clean, under the paper's attacks, the drop under attack, and each attack, with
                             Welch's CI over seeds (report_algorithms.py)
    training_cost.md / .png  training wall-clock and updates/s per method (hours per 500k steps, the
                             paper's unit)
    learning_curves.png      clean score against training step (when the sweep recorded curves)
    paper_comparison.md      the store against the paper's reported numbers, cell by cell (report_paper.py)
    lambda.md                every lambda of a method and dataset trained at several, beside the reported one
                             (report_lambda.py)
    claims.md                each claim of the paper's Section 5 about TD3+BC, reproduced / not reproduced /
                             inconclusive by CIs over seeds (the IQMs' bootstrap CIs beside them), with the rule
                             of each verdict (report_claims.py)
    summary.json             every number above, and the protocol every table and figure states
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orad import fileio, paper, stats
from orad.errors import ConfigError
from orad.report_data import (  # noqa: F401 (also re-exported: orad.report is where users look)
    MIN_RUNS, PAPER_EPS, TITLES, WORST, Collected, _aggregate, _profile_matrices, _rows_table, collect,
    dataset_type, evaluation_name, method_name, pooled_matrix, protocol_caption, score_matrix, shown)


# Every file a report can write. A figure with nothing to show is not written, so these are removed first: a
# folder never mixes a new report with a figure left from an older one.
REPORT_FILES = ("summary.json", "paper_comparison.md", "claims.md", "table1.md", "table1.tex", "aggregate.md",
                "per_task.md", "improvement.md", "algorithms.md", "lambda.md", "training_cost.md", "aggregate.png", "robustness.png",
                "profiles.png", "training_cost.png", "learning_curves.png")


def write_report(store_path: str | Path, out: str | Path, select: str = "paper", reps: int = 2_000,
                 lam: float | None = None) -> Path:
    """Write every table and figure of the module docstring into `out` (replacing an older report there;
    other files are left alone); returns `out`. `lam`: with select="fixed", the lambda of every defense."""
    if not isinstance(reps, int) or reps < 100:
        raise ConfigError(f"--reps must be an integer >= 100 (got {reps!r})")
    data = collect(store_path, select, lam)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    methods = list(data.cells)
    # Table 1 leaves out a method a sweep is still filling (it would shrink to the datasets done so far), unless
    # every method is still filling
    in_table1 = [m for m in methods if m not in data.filling] or methods
    shared = [d for d in data.datasets if all(d in data.cells[m] for m in in_table1)]
    full = [m for m in methods if all(d in data.cells[m] for d in data.datasets)]
    groups = {t: [d for d in data.datasets if dataset_type(d) == t]
              for t in dict.fromkeys(dataset_type(d) for d in data.datasets)}
    if len(groups) > 1 or len(data.datasets) > 1:
        groups["overall"] = list(data.datasets)

    summary: dict = {
        "store": str(store_path), "protocol": data.protocol, "protocol_caption": protocol_caption(data.protocol),
        "lambda_selection": select, "datasets": data.datasets, "table_eps": data.table_eps,
        "evaluations": [n for n, _, _ in data.evaluations],
        "lambda": {m: {d: c.lam for d, c in data.cells[m].items()} for m in methods},
        "table1": {"datasets": shared, "methods": {}, "still_filling": [m for m in methods if m not in in_table1]},
        "aggregate": {"methods": full, "groups": {}},
        "robustness": {}, "per_task": {}, "improvement": {}, "training_cost": {},
    }
    if shared:
        for m in in_table1:
            summary["table1"]["methods"][m] = {
                e: a for e in data.table_evaluations if (a := _aggregate(data.cells[m], e, shared, reps))}
    for group, datasets in groups.items():
        summary["aggregate"]["groups"][group] = {
            m: {e: a for e in data.table_evaluations if (a := _aggregate(data.cells[m], e, datasets, reps))}
            for m in full}
    for m in full:  # overall IQM against eps, per attack
        curves = {}
        for attack in data.attacks:
            series = [(0.0, "clean")] if "clean" in summary["evaluations"] else []
            series += [(e, n) for n, a, e in data.evaluations if a == attack]
            if len(series) < 2:
                continue
            curves[attack] = [{"eps": e, **({"iqm": a["iqm"]} if (a := _aggregate(
                data.cells[m], n, data.datasets, reps)) else {})} for e, n in series]
        summary["robustness"][m] = curves
    for m in methods:
        summary["per_task"][m] = {
            d: {n: cell.mean_std(n) for n in cell.scores} for d, cell in data.cells[m].items()}
        runs = [r for cell in data.cells[m].values() for r in cell.runs.values() if r["updates_per_s"]]
        if runs:
            by_machine: dict = {}
            for r in runs:
                by_machine.setdefault(r.get("machine") or NOT_RECORDED, []).append(r)
            summary["training_cost"][m] = {**_cost(runs), "machines": {k: _cost(v) for k, v in by_machine.items()}}
    summary["improvement_attacks"] = per_dataset_attacks(data)
    summary["improvement"] = _improvements(data, methods, summary["improvement_attacks"], reps)
    from orad import report_paper

    summary["paper_comparison"] = report_paper.compare(data, reps)
    from orad import report_claims

    summary["claims"] = report_claims.check(data, reps)
    from orad import report_lambda

    summary["lambda_sensitivity"] = report_lambda.compare(data)
    from orad import report_algorithms

    summary["algorithms"] = report_algorithms.compare(data, summary["improvement_attacks"])

    for name in REPORT_FILES:  # only now: a store that cannot be reported leaves the older report whole
        (out / name).unlink(missing_ok=True)
    fileio.write_json(out / "summary.json", _significant(summary))
    (out / "paper_comparison.md").write_text(report_paper.render(summary["paper_comparison"], data))
    (out / "claims.md").write_text(report_claims.render(summary["claims"], data))
    (out / "table1.md").write_text(_table1(summary, data, markdown=True))
    (out / "table1.tex").write_text(_table1(summary, data, markdown=False))
    (out / "aggregate.md").write_text(_aggregate_table(summary, data))
    (out / "per_task.md").write_text(_per_task(summary, data))
    (out / "improvement.md").write_text(_improvement_table(summary))
    (out / "lambda.md").write_text(report_lambda.render(summary["lambda_sensitivity"], data))
    (out / "algorithms.md").write_text(report_algorithms.render(summary["algorithms"], data))
    (out / "training_cost.md").write_text(_cost_table(summary))
    from orad import report_figures

    note = summary["protocol_caption"]
    report_figures.aggregate(summary, data.table_evaluations, out / "aggregate.png", note)
    report_figures.robustness(summary, out / "robustness.png", note)
    report_figures.profiles(_profile_matrices(data, full), out / "profiles.png", reps, note)
    report_figures.training_cost(summary, out / "training_cost.png", note)
    report_figures.learning_curves(data, out / "learning_curves.png", note)
    return out


NOT_RECORDED = "not recorded"  # runs finished before orad recorded the machine (2026-12-18)


def _cost(runs: list[dict]) -> dict:
    """Mean training rate and hours per 500k steps (the paper's unit) of some runs."""
    hours = np.array([500_000 / r["updates_per_s"] / 3600 for r in runs])
    return {"runs": len(runs), "updates_per_s": float(np.mean([r["updates_per_s"] for r in runs])),
            "hours_per_500k": float(hours.mean()), "hours_per_500k_std": float(hours.std()),
            "wall_clock_s": float(np.mean([r["wall_clock_s"] for r in runs]))}


def _significant(value, digits: int = 12):
    """`value` with every float cut to `digits` significant digits: the last bits of a mean or a bootstrap
    bound can differ between CPUs, and summary.json must regenerate byte for byte from its store on any
    machine (no number here is meaningful to more than a few digits)."""
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, dict):
        return {k: _significant(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_significant(v, digits) for v in value]
    return value


def _improvements(data: Collected, methods: list[str], attacks: list[str], reps: int) -> dict:
    """P(defended > undefended) per defended method, on the datasets both have: clean, and under attack
    (every attack at the table eps as a task of its own)."""
    results = {}
    attacked = data.attacked_evaluations
    appendix = paper.appendix_by_dataset()
    for m in methods:
        base = m.split(" + ")[0]
        if m == base or base not in data.cells:
            continue
        datasets = [d for d in data.datasets if d in data.cells[m] and d in data.cells[base]]
        entry = {"against": base, "datasets": datasets}
        for label, names in (("clean", ["clean"]), ("attacked", attacked)):
            pairs = [(score_matrix(data.cells[m], n, datasets), score_matrix(data.cells[base], n, datasets))
                     for n in names]
            pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
            if not pairs or not datasets:
                continue
            runs = min(min(x.shape[0], y.shape[0]) for x, y in pairs)
            x = np.concatenate([p[0][:runs] for p in pairs], axis=1)
            y = np.concatenate([p[1][:runs] for p in pairs], axis=1)
            entry[label] = stats.probability_of_improvement(x, y, reps=reps).as_dict()
        entry["per_dataset"] = _per_dataset_effects(data, m, base, datasets, attacks, reps, appendix)
        results[m] = entry
    return results


def per_dataset_attacks(data: Collected) -> list[str]:
    """The evaluations pooled as "under attack" per dataset: the paper's four attacks at the table eps, as
    claims.md pools them (every attack at the table eps where the store has none of the four)."""
    if data.table_eps is None:  # a store of clean evaluations only
        return []
    four = [evaluation_name(a, data.table_eps) for a in paper.PAPER_ATTACKS]
    return [n for n in four if n in data.attacked_evaluations] or data.attacked_evaluations


def _per_dataset_effects(data: Collected, m: str, base: str, datasets: list[str], attacks: list[str],
                         reps: int, appendix: dict) -> dict:
    """Per dataset, IQM(defended) - IQM(undefended), clean and under `attacks` (each a task), with the
    95% bootstrap CI of the difference (each method's runs resampled on their own, as claims.md does): the
    numbers a per-dataset reading needs, where claims.md pools the datasets of a type. Beside it, the difference
    of the means over seeds (each seed's mean over the tasks) with Welch's 95% CI: with 3 seeds a side the
    bootstrap, which resamples each task's runs on their own, is narrower than the seeds allow, and Welch's is the
    test a reading's verdict on one dataset rests on."""
    effects = {}
    for dataset in datasets:
        entry = {}
        for label, names in (("clean", ["clean"]), ("attacked", attacks)):
            x, y = pooled_matrix(data.cells[m], names, [dataset]), pooled_matrix(data.cells[base], names, [dataset])
            if x is None or y is None:  # a row of each is one run: its mean over the tasks is that seed's score
                continue
            c = stats.compare_iqm(x, y, paired=False, reps=reps)
            entry[label] = {"x": c.x, "y": c.y, "difference": c.difference.as_dict(), "runs": [len(x), len(y)],
                            "shown": shown(c.difference, min(len(x), len(y)))}
            if min(len(x), len(y)) >= MIN_RUNS:
                seeds = stats.welch_difference(x.mean(axis=1), y.mean(axis=1))
                entry[label] |= {"seeds_difference": seeds.as_dict(), "shown_over_seeds": shown(seeds, len(x))}
        if per_attack := _per_attack_effects(data, m, base, dataset, attacks, appendix):
            entry["per_attack"] = per_attack
        effects[dataset] = entry
    return effects


def _per_attack_effects(data: Collected, m: str, base: str, dataset: str, attacks: list[str],
                        appendix: dict) -> dict:
    """Per attack on one dataset, the defense's effect over seeds: mean(defended) - mean(undefended) with Welch's
    95% CI and with the CI corrected for the k = len(attacks) contrasts a reading of this dataset looks at
    (Bonferroni: each at 1 - 0.05 / k), the sign shown only by the corrected one. Where the paper's appendix has
    both rows (TD3+BC at its eps), its difference too, with Welch's 95% CI from the rows' means and stds of its 5
    seeds, and orad's effect minus the paper's with the corrected CI (the two sides independent): 'differs' only
    where that excludes 0. `appendix`: the paper's appendix rows by (defense, dataset)."""
    from orad.report_paper import paper_parts  # the paper's side of every Welch interval against it

    if not attacks:  # a store with clean scores only: no attack to set the defense against
        return {}
    level = 1 - 0.05 / len(attacks)
    meta = data.methods[m]
    paper_rows = (None, None)
    if meta["algo"] == "td3bc":
        paper_rows = (appendix.get((meta["defense"], dataset)), appendix.get(("none", dataset)))
    out = {}
    for name in attacks:
        x, y = pooled_matrix(data.cells[m], [name], [dataset]), pooled_matrix(data.cells[base], [name], [dataset])
        if x is None or y is None or min(len(x), len(y)) < MIN_RUNS:
            continue
        x, y = x[:, 0], y[:, 0]
        corrected = stats.welch_difference(x, y, level)
        entry = {"x": float(x.mean()), "y": float(y.mean()), "difference": stats.welch_difference(x, y).as_dict(),
                 "corrected": corrected.as_dict(), "level": level, "shown": shown(corrected, len(x))}
        attack, eps = next((a, e) for n, a, e in data.evaluations if n == name)
        if all(paper_rows) and attack in paper.PAPER_ATTACKS and abs(eps - paper.PAPER_EPS) < 1e-12:
            defended, undefended = paper_rows
            theirs = defended.values[attack] - undefended.values[attack]
            their_parts = paper_parts([defended.std[attack]]) + paper_parts([undefended.std[attack]])
            low, high, _ = stats.satterthwaite_interval(theirs, their_parts)
            ours = stats.contrast_parts([(x, y)], paired=False)
            gap = entry["difference"]["value"] - theirs
            gap_low, gap_high, _ = stats.satterthwaite_interval(gap, ours + their_parts, level)
            entry["paper"] = {"x": defended.values[attack], "y": undefended.values[attack],
                              "difference": {"value": theirs, "low": low, "high": high},
                              "gap": {"value": gap, "low": gap_low, "high": gap_high},
                              "differs": "differs" if stats.Estimate(gap, gap_low, gap_high).excludes_zero
                              else "no difference shown"}
        out[name] = entry
    return out


def _interval(a: dict | None, metric: str = "iqm", clean: dict | None = None) -> str:
    if not a:
        return "-"
    e = a[metric]
    text = f"{e['value']:.2f} [{e['low']:.2f}, {e['high']:.2f}]"
    if clean and clean[metric]["value"]:
        text += f" ({100 * (e['value'] / clean[metric]['value'] - 1):+.0f}%)"
    return text


def _table1(summary: dict, data: Collected, markdown: bool) -> str:
    shared = summary["table1"]["datasets"]
    if not shared:
        return "No dataset is shared by every method: no Table 1 (see aggregate.md).\n"
    names = data.table_evaluations
    rows = []
    for m, entry in summary["table1"]["methods"].items():
        rows.append([m] + [_interval(entry.get(n), clean=entry.get("clean") if n != "clean" else None) for n in names])
    caption = (f"orad (not the paper's numbers: see paper_comparison.md): IQM of normalized scores over the "
               f"{len(shared)} dataset(s) every method has ({', '.join(shared)}) x seeds, 95% stratified-bootstrap "
               f"CI, change against clean; eps {summary['table_eps']}; worst@eps: per run the lowest score over "
               f"the attacks at that eps. {summary['protocol_caption']}")
    if filling := summary["table1"]["still_filling"]:
        caption += (f" Left out of this table while the store still has runs of it to finish (it would shrink the "
                    f"table to the datasets done so far; its finished cells are in per_task.md): {', '.join(filling)}.")
    return _rows_table(["method"] + names, rows, markdown, caption)


def _aggregate_table(summary: dict, data: Collected) -> str:
    names = data.table_evaluations
    methods = summary["aggregate"]["methods"]
    if not methods:
        return "No method covers every dataset of the store: no aggregate (see table1.md and per_task.md).\n"
    parts = [f"IQM, mean and median [95% CI] of the methods that cover every dataset ({len(data.datasets)}), "
             f"per dataset type and overall; eps {summary['table_eps']}. {summary['protocol_caption']}", ""]
    for group, by_method in summary["aggregate"]["groups"].items():
        for metric in stats.METRICS:
            rows = [[m] + [_interval(by_method[m].get(n), metric) for n in names] for m in methods]
            parts.append(_rows_table(["method"] + names, rows, True, f"### {group}: {metric}"))
    return "\n".join(parts)


def _per_task(summary: dict, data: Collected) -> str:
    names = [n for n, _, _ in data.evaluations]
    lines = ["Mean +- std of normalized scores over seeds (the std with ddof 0, numpy's default; times "
             "sqrt(n / (n - 1)) it is the sample std), per dataset and method (lambda as selected). "
             + summary["protocol_caption"], ""]
    for dataset in data.datasets:
        lines += [f"### {dataset}", "", "| method | lambda | " + " | ".join(names) + " |",
                  "|" + "---|" * (len(names) + 2)]
        for m, by_dataset in summary["per_task"].items():
            if dataset not in by_dataset:
                continue
            cells = by_dataset[dataset]
            lam = summary["lambda"][m][dataset]
            lines.append(f"| {m} | {lam:g} | " + " | ".join(
                f"{cells[n]['mean']:.2f} +- {cells[n]['std']:.2f}" if n in cells else "-" for n in names) + " |")
        lines.append("")
    return "\n".join(lines)


def _improvement_table(summary: dict) -> str:
    lines = ["Probability of improvement P(defended > undefended) over runs and tasks, 95% CI "
             "(attacked: every attack at the table eps counts as a task). " + summary["protocol_caption"], "",
             "| method | against | clean | attacked |", "|---|---|---|---|"]
    for m, entry in summary["improvement"].items():
        cells = [f"{entry[k]['value']:.2f} [{entry[k]['low']:.2f}, {entry[k]['high']:.2f}]" if k in entry else "-"
                 for k in ("clean", "attacked")]
        lines.append(f"| {m} | {entry['against']} | " + " | ".join(cells) + " |")
    per_dataset = [(m, d, e) for m, entry in summary["improvement"].items()
                   for d, e in entry.get("per_dataset", {}).items() if e]
    if per_dataset:
        attacks = summary["improvement_attacks"]
        lines += ["", "## Per dataset: IQM of the defended runs minus the undefended", "",
                  f"Under attack: {', '.join(attacks)} pooled (each a task), as claims.md pools the paper's four "
                  "attacks; 95% bootstrap CI of the difference, each method's runs resampled on their own. "
                  "Beside it, over seeds: the difference of the two methods' means of their seeds' scores (a "
                  "seed's score: its mean over the tasks) with Welch's 95% CI, the seeds as the independent "
                  "units; with 3 seeds a side the bootstrap is narrower than the seeds allow. 'higher' / 'lower' "
                  "only where the CI excludes 0.", "",
                  "| method | against | dataset | under attack: IQM defended / undefended | difference [95% CI] | "
                  "shown | over seeds: difference [Welch 95% CI] | shown over seeds | clean: IQM defended / "
                  "undefended | difference [95% CI] | shown | over seeds: difference [Welch 95% CI] | "
                  "shown over seeds |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m, dataset, e in per_dataset:
            cells = []
            for label in ("attacked", "clean"):
                if label not in e:
                    cells += ["-"] * 5
                    continue
                c, d = e[label], e[label]["difference"]
                w = c.get("seeds_difference")
                cells += [f"{c['x']:.2f} / {c['y']:.2f}", f"{d['value']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}]",
                          c["shown"], f"{w['value']:+.2f} [{w['low']:+.2f}, {w['high']:+.2f}]" if w else "-",
                          c.get("shown_over_seeds", "-")]
            lines.append(f"| {m} | {summary['improvement'][m]['against']} | {dataset} | " + " | ".join(cells) + " |")
        lines += _per_attack_table(summary, per_dataset)
    return "\n".join(lines) + "\n"


def _per_attack_table(summary: dict, per_dataset: list) -> list[str]:
    attacks = summary["improvement_attacks"]  # in the paper's order (summary.json sorts its keys)
    found = [(m, d, name, e["per_attack"][name]) for m, d, e in per_dataset for name in attacks
             if name in e.get("per_attack", {})]
    if not found:
        return []
    k = len(attacks)
    level = found[0][3]["level"]

    def interval(e: dict) -> str:
        return f"{e['value']:+.2f} [{e['low']:+.2f}, {e['high']:+.2f}]"

    lines = ["", "## Per dataset and attack: the defense's effect over seeds, against the paper's", "",
             f"Each of the {k} attacks above on its own: the defended seeds' mean minus the undefended seeds' with "
             f"Welch's 95% CI, and with the CI corrected for the {k} contrasts a reading of one dataset looks at "
             f"(Bonferroni: {100 * level:.4g}% each); 'higher' / 'lower' only where the corrected CI excludes 0. "
             "The paper's: its appendix means of the two rows (5 seeds each) and their difference with Welch's 95% "
             "CI from the rows' stds; 'orad - paper' is orad's effect minus the paper's with the corrected CI, "
             "'differs' only where that excludes 0 (the paper trained 500k steps and searched lambda per dataset).",
             "", "| method | against | dataset | attack | orad: defended / undefended | difference [Welch 95% CI] | "
             f"[corrected {100 * level:.4g}% CI] | shown (corrected) | paper: defended / undefended | "
             "paper's difference [Welch 95% CI] | orad - paper [corrected CI] | effect against the paper's |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, dataset, name, c in found:
        p = c.get("paper")
        theirs = ([f"{p['x']:.2f} / {p['y']:.2f}", interval(p["difference"]), interval(p["gap"]), p["differs"]]
                  if p else ["-"] * 4)
        lines.append(" | ".join([f"| {m}", summary["improvement"][m]["against"], dataset, name,
                                 f"{c['x']:.2f} / {c['y']:.2f}", interval(c["difference"]),
                                 interval(c["corrected"]).split(" ", 1)[1], c["shown"], *theirs]) + " |")
    return lines


def _cost_table(summary: dict) -> str:
    machines = {k for c in summary["training_cost"].values() for k in c["machines"]}
    lines = ["Training cost per method, per machine that trained the runs (the paper: TD3+BC 3.05 h, actor defense "
             "4.55 h, critic defense 5.56 h per 500k steps on its GPU). updates/s is each run's steady rate (the "
             "median of its logged chunks: time the process was stopped is not counted); the wall-clock is the "
             "whole training loop. " + ("Compare methods within one machine: the runs were trained on "
                                        f"{len(machines)} machines (or machines not recorded). "
                                        if len(machines) > 1 else "") + summary["protocol_caption"], "",
             "| method | machine | runs | updates/s | hours per 500k steps | mean wall-clock of a run (s) |",
             "|---|---|---:|---:|---:|---:|"]
    for m, entry in summary["training_cost"].items():
        for where, c in entry["machines"].items():
            lines.append(f"| {m} | {where} | {c['runs']} | {c['updates_per_s']:.1f} | {c['hours_per_500k']:.2f} +- "
                         f"{c['hours_per_500k_std']:.2f} | {c['wall_clock_s']:.0f} |")
    return "\n".join(lines) + "\n"
