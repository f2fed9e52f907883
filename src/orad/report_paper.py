"""`paper_comparison.md`: a store's numbers against the paper's own (orad.paper), cell by cell, like with like.

Four comparisons, each only where both sides have the same thing:
  - per dataset: every (method, dataset, evaluation) cell of the paper's appendix (TD3+BC, undefended and
    with each defense, mean +- std over 5 seeds) against orad's mean over seeds with its 95% bootstrap CI;
  - over the datasets both have: the paper's mean of its per-dataset means over exactly those datasets
    against orad's mean over the same datasets (never a different aggregate, such as the paper's 9-task one);
  - per dataset type: each appendix table's own MEAN row (its three tasks' mean) where orad has all three;
  - Table 1 (IQM over walker2d expert, medium-expert and medium-replay, all three algorithms): only when the
    store has all three walker2d datasets for the algorithm. The paper gives its IQMs without a spread, so
    where the appendix has the same three datasets (TD3+BC) each Table 1 cell also carries the like-with-like
    test: the appendix's mean over those datasets against orad's mean of the same runs, Welch's CI as above.
Each cell gets the change against clean on both sides and a plain verdict: whether the change goes the same
way (each side's change called up or down only where its 95% CI excludes 0: orad's paired over its runs, the
paper's from its rows' stds), and whether the paper's value lies inside orad's CI. Per-dataset and subset cells
also get the paper's own 95% CI of its mean (Student's t over its 5 seeds, taking the appendix's std as the
sample std; over several datasets, the mean of their means with Welch-Satterthwaite's degrees of freedom) and,
the verdict that counts,
Welch's 95% CI of the difference orad - paper from both sides' seeds: both are means of a few seeds with their
sample spread, so this is the like-with-like test, where orad's bootstrap CI over 3 seeds is only the range of
its seeds (its real coverage ~75%, not 95%). The paper's numbers were made at eps 0.05 with PGD 5 steps of
0.01, so orad's are taken at eps 0.05 (the comparison says so when the store lacks it). The per-dataset cells
also open the file as one grid (method and dataset by evaluation, each cell's orad - paper and its verdict), so
a reader sees where orad differs before reading the rows.
"""

from __future__ import annotations

from orad import paper, stats
from orad.report_data import (MIN_RUNS, Collected, _aggregate, _rows_table, dataset_type, evaluation_name, percent,
                              per_dataset, pooled_matrix, protocol_caption, score_matrix)

PAPER_TRAINING_ATTACK = {"critic": "critic", "actor": "actor"}  # the paper's example attack for each defense


def _change(value: float, clean: float) -> float | None:
    return value / clean - 1 if clean else None


def _sign(change: stats.Estimate | None) -> int | None:
    """+1 or -1 where a change's 95% CI excludes 0, 0 where it does not; None where it is untested."""
    if change is None:
        return None
    return (1 if change.value > 0 else -1) if change.excludes_zero else 0


def _direction(paper_change: stats.Estimate, orad_change: stats.Estimate | None) -> str:
    """The change against clean on both sides, each side called up or down only where its CI excludes 0, so
    'same direction' and 'OPPOSITE direction' are claimed only where both changes are shown."""
    word = {1: "up", -1: "down"}
    p, o = _sign(paper_change), _sign(orad_change)
    if o is None:  # one run: orad's change has no spread to test
        return f"paper {word[p]}" if p else "paper's change not shown"
    if p == o:
        return "same direction" if p else "neither change shown"
    if o == 0:
        return f"paper {word[p]}, orad's change not shown"
    if p == 0:
        return f"orad {word[o]}, paper's change not shown"
    return "OPPOSITE direction"


def paper_change_test(rows: list, attack: str, seeds: int = paper.PAPER_SEEDS) -> stats.Estimate:
    """The paper's change from clean under `attack` (attacked minus clean, in points) over its appendix `rows`
    (one per dataset: the mean of their changes), with Welch's 95% CI from the rows' stds. The appendix gives no
    covariance of a seed's clean and attacked scores, so the two are taken as independent: where they go
    together, as a policy's scores usually do, this interval is wider than the paired one would be."""
    centre = sum(r.values[attack] - r.values["clean"] for r in rows) / len(rows)
    parts = paper_parts([r.std[attack] for r in rows], seeds) + paper_parts([r.std["clean"] for r in rows], seeds)
    low, high, _ = stats.satterthwaite_interval(centre, parts)
    return stats.Estimate(centre, float(low), float(high))


def orad_change_test(cells: dict, evaluation: str, datasets: list[str]) -> stats.Estimate | None:
    """orad's change from clean under `evaluation` over `datasets` (attacked minus clean, in points, the mean of
    the datasets' changes) with the paired t 95% CI: each run is scored clean and attacked, so the test is on
    the run-by-run differences, each dataset a stratum. None with fewer than MIN_RUNS runs."""
    matrix = pooled_matrix(cells, ["clean", evaluation], datasets)
    if matrix is None or matrix.shape[0] < MIN_RUNS:
        return None
    k = len(datasets)
    return stats.compare_over_seeds(per_dataset(matrix[:, k:], matrix[:, :k], k), paired=True).difference


def _tested_direction(cells: dict, evaluation: str, datasets: list[str], rows: list, attack: str) -> dict:
    """The cell's tested changes from clean on both sides and the direction read from them (none for clean)."""
    if attack == "clean":
        return {}
    paper_test, orad_test = paper_change_test(rows, attack), orad_change_test(cells, evaluation, datasets)
    return {"paper_change_test": paper_test.as_dict(),
            "orad_change_test": None if orad_test is None else orad_test.as_dict(),
            "direction": _direction(paper_test, orad_test)}


def _inside(value: float, estimate: dict) -> str:
    if value < estimate["low"]:
        return "paper below orad's CI"
    if value > estimate["high"]:
        return "paper above orad's CI"
    return "paper inside orad's CI"


def paper_parts(stds: list[float], seeds: int = paper.PAPER_SEEDS) -> list[tuple[float, int]]:
    """The variance of each dataset's share of the paper's mean of `len(stds)` per-dataset means."""
    k = len(stds)
    return [(std ** 2 / seeds / k ** 2, seeds - 1) for std in stds]


def paper_interval(means: list[float], stds: list[float], seeds: int = paper.PAPER_SEEDS) -> tuple[float, float]:
    """The 95% Student-t CI of the paper's mean of per-dataset means, each from `seeds` runs with its std (one
    dataset: the plain t interval; several: their variances of the mean summed, Welch-Satterthwaite's degrees of
    freedom)."""
    low, high, _ = stats.satterthwaite_interval(sum(means) / len(means), paper_parts(stds, seeds))
    return low, high


def difference_interval(matrix, means: list[float], stds: list[float],
                        seeds: int = paper.PAPER_SEEDS) -> tuple[float, float, float, float | None]:
    """Welch's 95% CI of orad's mean of per-dataset means minus the paper's, over the same datasets: orad's
    (runs, datasets) score `matrix` against the paper's per-dataset means and stds of `seeds` runs each (sample
    stds on both sides); (difference, low, high, degrees of freedom). One dataset: Welch's two-sample t
    interval."""
    import numpy as np

    runs, k = matrix.shape
    ours = [(float(np.var(matrix[:, d], ddof=1)) / runs / k ** 2, runs - 1) for d in range(k)]
    difference = float(matrix.mean()) - sum(means) / k
    low, high, freedom = stats.satterthwaite_interval(difference, ours + paper_parts(stds, seeds))
    return difference, low, high, freedom


def _with_difference(cell: dict, matrix, rows: list, attack: str) -> dict:
    """`cell` with the paper's CI over its appendix `rows` (one per dataset) and, when orad's side has two runs
    or more, Welch's CI of orad - paper, whose verdict ('differs' where it excludes 0) ends the cell's."""
    means, stds = [r.values[attack] for r in rows], [r.std[attack] for r in rows]
    low, high = paper_interval(means, stds)
    cell = {"paper_ci": [low, high], **cell}
    if cell["runs"] >= MIN_RUNS:
        difference, d_low, d_high, freedom = difference_interval(matrix, means, stds)
        cell["difference"] = {"value": difference, "low": d_low, "high": d_high, "freedom": freedom}
        shown = stats.Estimate(difference, d_low, d_high).excludes_zero
        cell["verdict"] += "; " + ((f"orad {'higher' if difference > 0 else 'lower'}: differs") if shown
                                   else "no difference shown")
    return cell


def _cell(paper_value: float, paper_clean: float, aggregate: dict, metric: str, orad_clean: dict | None,
          attack: str, tested: dict | None = None) -> dict:
    """One comparison; `aggregate` is report_data._aggregate's (its `metric` estimate and its run count), `tested`
    _tested_direction's (absent where the paper gives no spread, as for Table 1's IQMs: no direction claimed)."""
    estimate = aggregate[metric]
    paper_change = _change(paper_value, paper_clean) if attack != "clean" else None
    orad_change = _change(estimate["value"], orad_clean["value"]) if attack != "clean" and orad_clean else None
    # a bootstrap of one run per dataset has no spread: its zero-width "CI" would put every paper value outside
    inside = _inside(paper_value, estimate) if aggregate["runs"] >= MIN_RUNS else "one run: no CI"
    tested = tested or {}
    verdict = "; ".join(v for v in (tested.get("direction", ""), inside) if v)
    return {"paper": paper_value, "paper_change": paper_change, "orad": estimate, "runs": aggregate["runs"],
            "orad_change": orad_change, **tested, "verdict": verdict}


def _mean_of_datasets(method: str, cells: dict, rows: list, names: dict, reps: int) -> list:
    """One method's cells of the paper's mean of its appendix `rows` (one per dataset) against orad's mean of its
    runs on the same datasets, with both CIs and Welch's test (per evaluation)."""
    datasets = [r.datasets[0] for r in rows]
    paper_mean = {k: sum(r.values[k] for r in rows) / len(rows) for k in names}  # = paper.appendix_mean
    orad_clean = (_aggregate(cells, "clean", datasets, reps) or {}).get("mean")
    out = []
    for attack, name in names.items():
        estimate = _aggregate(cells, name, datasets, reps)
        if estimate:
            cell = _cell(paper_mean[attack], paper_mean["clean"], estimate, "mean", orad_clean, attack,
                         _tested_direction(cells, name, datasets, rows, attack))
            out.append({"method": method, "datasets": datasets, "evaluation": name,
                        **_with_difference(cell, score_matrix(cells, name, datasets), rows, attack)})
    return out


def _method_note(meta: dict) -> str:
    expected = PAPER_TRAINING_ATTACK.get(meta["defense"])
    if expected and meta["training_attack"] != expected:
        return f" (training attack {meta['training_attack']}; the paper's example: {expected})"
    return ""


def compare(data: Collected, reps: int) -> dict:
    """Every comparable cell, grouped as in the module text; also what could not be compared and why."""
    out: dict = {"per_dataset": [], "subset": [], "by_type": [], "table1": [], "not_compared": []}
    eps = paper.PAPER_EPS
    names = {"clean": "clean", **{a: evaluation_name(a, eps) for a in paper.PAPER_ATTACKS}}
    if not any(n == names["critic"] or n == names["random"] for n, _, _ in data.evaluations):
        out["not_compared"].append(f"the store has no evaluation at the paper's eps {eps}: no attacked cell compared")
    appendix = paper.appendix_by_dataset()
    for method, meta in data.methods.items():
        cells = data.cells[method]
        if meta["algo"] == "td3bc":
            mine = [d for d in data.datasets if d in cells and (meta["defense"], d) in appendix]
            for dataset in mine:
                row = appendix[(meta["defense"], dataset)]
                orad_clean = (_aggregate(cells, "clean", [dataset], reps) or {}).get("mean")
                for attack, name in names.items():
                    estimate = _aggregate(cells, name, [dataset], reps)
                    if estimate:
                        cell = _cell(row.values[attack], row.values["clean"], estimate, "mean", orad_clean, attack,
                                     _tested_direction(cells, name, [dataset], [row], attack))
                        out["per_dataset"].append({
                            "method": method + _method_note(meta), "dataset": dataset, "evaluation": name,
                            "source": row.source, "paper_std": row.std[attack],
                            **_with_difference(cell, score_matrix(cells, name, [dataset]), [row], attack)})
            if len(mine) > 1:
                out["subset"] += _mean_of_datasets(method + _method_note(meta), cells,
                                                   [appendix[(meta["defense"], d)] for d in mine], names, reps)
            tables: dict = {}  # the appendix's tables by dataset type; each one's MEAN row is its tasks' mean
            for (defense, d), row in appendix.items():
                if defense == meta["defense"]:
                    tables.setdefault(dataset_type(d), []).append(row)
            for kind, table in tables.items():
                if all(r.datasets[0] in cells for r in table):
                    out["by_type"] += [{"type": kind, **c} for c in _mean_of_datasets(
                        method + _method_note(meta), cells, table, names, reps)]
        table1 = next((r for r in paper.table1_rows() if r.algo == meta["algo"] and r.defense == meta["defense"]),
                      None)
        if table1 is None:
            continue
        missing = [d for d in table1.datasets if d not in cells]
        if missing:
            out["not_compared"].append(f"{method} against Table 1: Table 1 is the IQM over {', '.join(table1.datasets)}"
                                       f"; this store lacks {', '.join(missing)}")
            continue
        orad_clean = (_aggregate(cells, "clean", list(table1.datasets), reps) or {}).get("iqm")
        # the like-with-like test of Table 1's datasets: the appendix rows' mean against orad's (TD3+BC only)
        same = (_mean_of_datasets(method, cells, [appendix[(meta["defense"], d)] for d in table1.datasets], names,
                                  reps)
                if meta["algo"] == "td3bc" and all((meta["defense"], d) in appendix for d in table1.datasets)
                else [])
        means = {c["evaluation"]: c for c in same}
        for attack, name in names.items():
            estimate = _aggregate(cells, name, list(table1.datasets), reps)
            if estimate:
                cell = {"method": method, "evaluation": name,
                        **_cell(table1.values[attack], table1.values["clean"], estimate, "iqm", orad_clean, attack)}
                if name in means:
                    cell["appendix_mean"] = means[name]
                out["table1"].append(cell)
    return out


def _orad_text(cell: dict) -> str:
    e = cell["orad"]
    if cell["runs"] < MIN_RUNS:
        return f"{e['value']:.2f} (1 run)"
    return f"{e['value']:.2f} [{e['low']:.2f}, {e['high']:.2f}]"


def _interval_text(interval: list[float]) -> str:
    return f"[{interval[0]:.2f}, {interval[1]:.2f}]"


def _appendix_mean_text(cell: dict | None) -> list[str]:
    """Table 1's three columns of the appendix means' test (a cell of _mean_of_datasets): the two means, Welch's
    CI of the difference, and its verdict: the tested direction and whether the two differ (the IQM's verdict
    places the paper's IQM against orad's CI; the paper gives its IQMs no spread, so no direction is tested on
    them)."""
    if cell is None:
        return ["-", "-", "-"]
    verdict = "; ".join(v for v in (cell.get("direction"), cell["verdict"].rsplit("; ", 1)[-1]
                                    if "difference" in cell else None) if v) or "-"
    return [f"{cell['paper']:.2f} / {cell['orad']['value']:.2f}", _difference_text(cell), verdict]


def _difference_text(cell: dict) -> str:
    d = cell.get("difference")
    return "-" if d is None else f"{d['value']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}]"


def _differs(cell: dict) -> str | None:
    """"higher" or "lower" where Welch's CI of orad - paper excludes 0 (the verdict's last clause), else None."""
    return next((w for w in ("higher", "lower") if cell["verdict"].endswith(f"orad {w}: differs")), None)


def _at_a_glance(per_dataset: list[dict]) -> str:
    """The per-dataset section on one screen: a row per method and dataset, orad - paper in each evaluation's
    column, named where it differs (the intervals are in the section's rows)."""
    evaluations = list(dict.fromkeys(c["evaluation"] for c in per_dataset))
    grid: dict = {}
    for c in per_dataset:
        grid.setdefault((c["method"], c["dataset"]), {})[c["evaluation"]] = c

    def entry(cell: dict | None) -> str:
        if cell is None or "difference" not in cell:
            return "-"
        word = _differs(cell)
        return f"{cell['difference']['value']:+.1f}" + (f" {word}" if word else "")

    rows = [[method, dataset, *(entry(by_name.get(n)) for n in evaluations)]
            for (method, dataset), by_name in grid.items()]
    return _rows_table(
        ["method", "dataset", *evaluations], rows, True,
        "## At a glance: orad - paper per dataset\n\nEach entry is the difference of means orad - paper of one cell "
        "of the next section, followed by 'higher' or 'lower' where Welch's 95% CI of it excludes 0 (blank: no "
        "difference shown; '-': one run, no test). The intervals and the paper's rows are in the next section.")


def render(comparison: dict, data: Collected) -> str:
    caption = protocol_caption(data.protocol)
    paper_protocol = (f"The paper: D4RL v2 datasets (gym, mujoco-py), {paper.PAPER_STEPS // 1000}k steps, "
                      f"{paper.PAPER_SEEDS} seeds, eps {paper.PAPER_EPS} with PGD 5 steps of 0.01, lambda searched "
                      "over {0.1, 0.5, 1, 5, 10} (best reported).")
    parts = ["# orad against the paper, cell by cell", "",
             f"orad: {caption}", "", paper_protocol, "",
             "Verdicts: the direction of the change against clean on both sides, and whether the paper's value "
             "lies inside orad's 95% bootstrap CI. A side's change (attacked minus clean, in points) is called up "
             "or down only where its 95% CI excludes 0: orad's by the paired t test over its runs (each run "
             "scored clean and attacked; over several datasets, each a stratum), the paper's by Welch's from its "
             "rows' stds (the appendix gives no pairing, so its interval is the unpaired one, wider where a seed's clean and "
             "attacked scores go together); so 'same "
             "direction' and 'OPPOSITE direction' are said only where both changes are shown, and the changes "
             "with their CIs are in summary.json (paper_change_test, orad_change_test). With few seeds orad's "
             "bootstrap CI only reflects the spread of those seeds, and orad's datasets are not D4RL's, so "
             "'outside' is expected for clean scores; the direction is the comparison that carries over. The "
             "paper's own 95% "
             f"CI of its mean (Student's t over its {paper.PAPER_SEEDS} seeds, the appendix's std taken as the "
             "sample std; over several datasets, of the mean of their means, Welch-Satterthwaite degrees of "
             "freedom) is given too. Whether the two differ is read from Welch's 95% CI of the difference orad - "
             "paper, from both sides' seeds (sample stds; Welch-Satterthwaite degrees of freedom): 'differs' only "
             "where it excludes 0. This is the like-with-like test of two means of a few seeds; orad's bootstrap "
             "CI is not, since over 3 seeds it is the range of the seeds (its coverage is ~75%, not 95%).", ""]
    sources = paper.sources()
    if comparison["per_dataset"]:
        rows = [[c["method"], c["dataset"], c["evaluation"], f"{c['paper']:.2f} +- {c['paper_std']:.2f}",
                 _interval_text(c["paper_ci"]), percent(c["paper_change"]), _orad_text(c),
                 percent(c["orad_change"]), _difference_text(c), c["verdict"]]
                for c in comparison["per_dataset"]]
        used = sorted({c["source"] for c in comparison["per_dataset"]})
        tested = [c for c in comparison["per_dataset"] if c["evaluation"] != "clean" and "difference" in c]
        higher = sum(_differs(c) == "higher" for c in tested)
        lower = sum(_differs(c) == "lower" for c in tested)
        parts.append(_at_a_glance(comparison["per_dataset"]))
        parts.append(_rows_table(
            ["method", "dataset", "evaluation", "paper mean +- std", "paper 95% CI", "paper vs clean",
             "orad mean [95% CI]", "orad vs clean", "orad - paper [95% CI, Welch]", "verdict"], rows, True,
            "## Per dataset: the paper's appendix (TD3+BC), mean over seeds\n\nSources: "
            + "; ".join(sources[s]["where"] for s in used) + f".\n\nAttacked cells with Welch's test: "
            f"{len(tested)}, of which {higher + lower} differ ({higher} orad higher, {lower} orad lower); "
            f"{len(tested) - higher - lower} show no difference."))
    if comparison["subset"]:
        rows = [[c["method"], ", ".join(c["datasets"]), c["evaluation"], f"{c['paper']:.2f}",
                 _interval_text(c["paper_ci"]), percent(c["paper_change"]), _orad_text(c),
                 percent(c["orad_change"]), _difference_text(c), c["verdict"]]
                for c in comparison["subset"]]
        parts.append(_rows_table(
            ["method", "datasets", "evaluation", "paper mean", "paper 95% CI", "paper vs clean",
             "orad mean [95% CI]", "orad vs clean", "orad - paper [95% CI, Welch]", "verdict"], rows, True,
            "## Over the datasets both have: the mean of all runs (the paper's from its appendix rows of exactly "
            "these datasets)"))
    if comparison["by_type"]:
        rows = [[c["method"], c["type"], c["evaluation"], f"{c['paper']:.2f}", _interval_text(c["paper_ci"]),
                 percent(c["paper_change"]), _orad_text(c), percent(c["orad_change"]), _difference_text(c),
                 c["verdict"]] for c in comparison["by_type"]]
        parts.append(_rows_table(
            ["method", "dataset type", "evaluation", "paper MEAN row", "paper 95% CI", "paper vs clean",
             "orad mean [95% CI]", "orad vs clean", "orad - paper [95% CI, Welch]", "verdict"], rows, True,
            "## Per dataset type: the appendix tables' MEAN rows\n\nEach appendix table (expert, medium-expert, "
            "medium-replay) ends in a MEAN row, the mean of its three tasks' means; it is compared where orad has "
            "all three datasets of the table for the method, against orad's mean of its runs on them. The paper "
            "column is computed from the task rows; the paper's printed MEAN row agrees with it to its rounding "
            "(0.01 at most: tests/test_paper_scores.py)."))
    if comparison["table1"]:
        rows = [[c["method"], c["evaluation"], f"{c['paper']:.2f}", percent(c["paper_change"]), _orad_text(c),
                 percent(c["orad_change"]), c["verdict"], *_appendix_mean_text(c.get("appendix_mean"))]
                for c in comparison["table1"]]
        parts.append(_rows_table(
            ["method", "evaluation", "paper IQM", "paper vs clean", "orad IQM [95% CI]", "orad vs clean",
             "verdict (IQM)", "paper's appendix mean / orad mean, same datasets", "orad - paper [95% CI, Welch]",
             "verdict (means)"], rows, True,
            "## Table 1: IQM over walker2d expert, medium-expert and medium-replay\n\nThe paper gives its IQMs "
            "without a spread, so the IQM verdict only places the paper's value against orad's bootstrap CI. The "
            "tests of a difference and of the direction are on the means: the paper's appendix rows of the same "
            "three datasets (TD3+BC) against orad's mean of the same runs, Welch's 95% CI from both sides' seeds, "
            "as in the sections above. The paper's IQM and its appendix mean need not agree: they are two statistics of its runs."))
    if comparison["not_compared"]:
        parts += ["## Not compared", ""] + [f"- {line}" for line in comparison["not_compared"]] + [""]
    return "\n".join(parts)
