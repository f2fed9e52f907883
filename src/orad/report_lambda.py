"""`lambda.md`: the methods and datasets a store holds at more than one lambda (a sensitivity panel, or a lambda
search), every lambda beside the one the other tables report.

The other tables show one lambda per method and dataset (report_data.collect's selection), so without this file a
panel's other lambdas would be in the store and nowhere in the report. Per lambda: the mean +- std over seeds of
every evaluation (as per_task.md), and the difference of its mean from the reported lambda's with Welch's 95% CI
over seeds (both sides' every seed, also where the first-seed selection leaves seed 0 out of the other tables).
Where the paper's appendix has the method and dataset (TD3+BC), its row is shown too, with each lambda's
difference from it (Welch's CI, as paper_comparison.md tests a cell): the paper searched lambda in
{0.1, 0.5, 1, 5, 10} per dataset and reports the best without saying which, so its row is at an unknown lambda.
"""

from __future__ import annotations

import numpy as np

from orad import paper, stats
from orad.report_data import MIN_RUNS, Collected, evaluation_name, protocol_caption


def compare(data: Collected) -> list[dict]:
    """One entry per (method, dataset) with two finished lambdas or more: each lambda's scores and its
    difference from the reported lambda's."""
    appendix = paper.appendix_by_dataset()
    names = [n for n, _, _ in data.evaluations]
    out = []
    for method, by_dataset in data.lambdas.items():
        for dataset, lams in by_dataset.items():
            if len(lams) < 2:
                continue
            reported = data.cells.get(method, {}).get(dataset)
            base = lams[reported.lam] if reported else None
            rows = []
            for lam, cell in lams.items():
                row = {"lambda": lam, "runs": len(cell.runs), "reported": base is cell, "scores": {}, "difference": {}}
                for name in names:
                    seeds = cell.scores.get(name)
                    if not seeds:
                        continue
                    row["scores"][name] = cell.mean_std(name)
                    values = np.array([seeds[s] for s in sorted(seeds)])
                    reference = base.scores.get(name) if base is not None and base is not cell else None
                    if reference and min(len(seeds), len(reference)) >= MIN_RUNS:
                        difference = stats.welch_difference(values, np.array([reference[s] for s in sorted(reference)]))
                        row["difference"][name] = {**difference.as_dict(), "shown": difference.excludes_zero}
                rows.append(row)
            entry = {"method": method, "dataset": dataset, "reported": reported.lam if reported else None,
                     "lambdas": rows}
            meta = data.methods.get(method)
            if meta and meta["algo"] == "td3bc" and (theirs := appendix.get((meta["defense"], dataset))):
                entry["paper"] = {evaluation_name(a, paper.PAPER_EPS): {"mean": v, "std": theirs.std[a]}
                                  for a, v in theirs.values.items()}
                for r, cell in zip(rows, lams.values()):  # each lambda against the paper's searched one
                    r["paper_difference"] = _against_paper(cell, entry["paper"])
            out.append(entry)
    return out


def _against_paper(cell, paper_row: dict) -> dict:
    """Welch's 95% CI of this lambda's mean minus the paper's row, per evaluation both have (report_paper's
    test: the paper's std taken as the sample std of its 5 seeds)."""
    from orad.report_paper import difference_interval

    out = {}
    for name, theirs in paper_row.items():
        seeds = cell.scores.get(name)
        if not seeds or len(seeds) < MIN_RUNS:
            continue
        matrix = np.array([[seeds[s]] for s in sorted(seeds)])
        difference = stats.Estimate(*difference_interval(matrix, [theirs["mean"]], [theirs["std"]])[:3])
        out[name] = {**difference.as_dict(), "shown": difference.excludes_zero}
    return out


def _difference_rows(rows: list[dict], key: str, shown: list[str]) -> list[str]:
    return [f"| {r['lambda']:g} | " + " | ".join(
        f"{d['value']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}]{' *' if d['shown'] else ''}"
        if (d := r[key].get(n)) else "-" for n in shown) + " |" for r in rows if r.get(key)]


def render(entries: list[dict], data: Collected) -> str:
    names = [n for n, _, _ in data.evaluations]
    selection = {"paper": "the lambda with the best mean under attack (the paper's rule; optimistic: the same "
                          "evaluations choose and report)",
                 "first-seed": "the lambda chosen on seed 0 (left out of the other tables, kept here)",
                 "fixed": f"lambda {data.protocol.get('lambda_fixed', 0):g} for every defense, fixed in advance"}
    lines = ["# Lambda: every lambda the store holds for a method and dataset", "",
             f"The other tables report one lambda per method and dataset: {selection[data.select]}. Here every "
             "lambda with all its runs done: the mean +- std of normalized scores over seeds (std with ddof 0, as "
             "per_task.md), and below each table its mean's difference from the reported lambda's, with Welch's 95% "
             "CI over seeds (each side's seeds its independent runs); * marks a CI that excludes 0. These are many "
             "contrasts, and no correction for their number is applied: read a single * with care. The paper's row, "
             "where its appendix has one, is at the lambda it found best in {0.1, 0.5, 1, 5, 10}, which it does "
             "not name (5 seeds, eps 0.05, its std as printed), and the last table of each section is every "
             "lambda's difference from it. " + protocol_caption(data.protocol), ""]
    if not entries:
        lines.append("No method and dataset of this store has more than one lambda with all its runs done: "
                     "nothing to compare.")
        return "\n".join(lines) + "\n"
    for entry in entries:
        shown = [n for n in names if any(n in r["scores"] for r in entry["lambdas"])]
        reported = entry["reported"]
        lines += [f"### {entry['method']} on {entry['dataset']}", "",
                  "| lambda | runs | " + " | ".join(shown) + " |", "|" + "---|" * (len(shown) + 2)]
        for r in entry["lambdas"]:
            label = f"{r['lambda']:g}" + (" (reported)" if r["reported"] else "")
            lines.append(f"| {label} | {r['runs']} | " + " | ".join(
                f"{c['mean']:.2f} +- {c['std']:.2f}" if (c := r["scores"].get(n)) else "-" for n in shown) + " |")
        if "paper" in entry:
            lines.append(f"| the paper (searched) | {paper.PAPER_SEEDS} | " + " | ".join(
                f"{c['mean']:.2f} +- {c['std']:.2f}" if (c := entry["paper"].get(n)) else "-" for n in shown) + " |")
        lines.append("")
        others = [r for r in entry["lambdas"] if r["difference"]]
        if reported is None:
            lines += ["No lambda of this cell is reported in the other tables: no difference to show.", ""]
        elif others:
            lines += [f"Difference from lambda {reported:g} (mean over seeds, Welch's 95% CI):", "",
                      "| lambda | " + " | ".join(shown) + " |", "|" + "---|" * (len(shown) + 1)]
            lines += _difference_rows(others, "difference", shown) + [""]
        if "paper" in entry:
            columns = [n for n in shown if n in entry["paper"]]
            lines += ["Difference from the paper's row (Welch's 95% CI; the paper's std as the sample std of its "
                      f"{paper.PAPER_SEEDS} seeds):", "", "| lambda | " + " | ".join(columns) + " |",
                      "|" + "---|" * (len(columns) + 1)]
            lines += _difference_rows(entry["lambdas"], "paper_difference", columns) + [""]
    return "\n".join(lines)
