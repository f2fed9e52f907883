"""`algorithms.md`: each undefended algorithm against undefended TD3+BC, clean and under the paper's attacks, with
the seeds as the independent units.

improvement.md sets each defense against its own algorithm; nothing there says whether another algorithm (IQL,
CQL, BCQ) is more or less robust than TD3+BC under the same attacks, a result the paper does not report. Here, per
dataset both algorithms have and pooled over all of them:
  clean      mean(other) - mean(TD3+BC) over seeds, Welch's 95% CI;
  attacked   the same on the paper's four attacks at the table eps pooled (a seed's score: its mean over them);
  drop       how much each algorithm loses under attack, (a seed's attacked score - its clean score), and
             drop(other) - drop(TD3+BC) with Welch's 95% CI: the robustness proper, apart from the clean level;
  per attack each of the paper's attacks and the worst case on its own, at every eps of the store, with the CI
             corrected for the k contrasts at that eps (Bonferroni, 1 - 0.05 / k each).
Pooled over datasets, each side's level is the mean over datasets of its seeds' means, and the CI is
stats.compare_over_seeds' (Welch's per dataset, Satterthwaite's degrees of freedom), with the relative change
other / TD3+BC - 1 and Fieller's CI beside the difference. 'higher' / 'lower' only where the CI excludes 0. Each
side is its algorithm's own protocol (steps, hyperparameters); the caption says which.
"""

from __future__ import annotations

import numpy as np

from orad import paper, stats
from orad.report_data import (MIN_RUNS, TITLES, WORST, Collected, evaluation_name, per_dataset, pooled_matrix,
                              protocol_caption, shown)


def _baseline(data: Collected) -> str | None:
    """The undefended method every other undefended one is set against: TD3+BC's (the paper's algorithm), else the
    first undefended method of the report's order."""
    undefended = [m for m in data.cells if data.methods[m]["defense"] == "none"]
    return next((m for m in undefended if m == TITLES["td3bc"]), undefended[0] if undefended else None)


def _entry(groups: list[tuple[np.ndarray, np.ndarray]], level: float = 0.95) -> dict:
    """x against y over seeds (one (x, y) per dataset, a score per run): levels, difference, relative change."""
    c = stats.compare_over_seeds(groups, paired=False, level=level)
    runs = min(min(len(x), len(y)) for x, y in groups)
    return {"x": c.x, "y": c.y, "difference": c.difference.as_dict(), "shown": shown(c.difference, runs),
            "relative": c.relative.as_dict() if c.relative else None, "runs": runs}


def _strata(data: Collected, m: str, base: str, names: list[str], datasets: list[str]) -> list | None:
    """Per dataset, (m's runs, base's runs), each run's mean over `names`; None without runs enough."""
    x = pooled_matrix(data.cells[m], names, datasets)
    y = pooled_matrix(data.cells[base], names, datasets)
    if x is None or y is None or min(len(x), len(y)) < MIN_RUNS:
        return None
    return per_dataset(x, y, len(datasets))


def _drops(data: Collected, m: str, base: str, attacks: list[str], datasets: list[str]) -> list | None:
    """Per dataset, each side's (attacked - clean) per run: a run's mean over `attacks` minus its clean score."""
    def drops(method):
        matrix = pooled_matrix(data.cells[method], ["clean", *attacks], datasets)
        if matrix is None or len(matrix) < MIN_RUNS:
            return None
        k = len(datasets)  # columns evaluation by evaluation: clean is the first k
        clean = matrix[:, :k]
        attacked = matrix[:, k:].reshape(len(matrix), len(attacks), k).mean(axis=1)
        return attacked - clean

    x, y = drops(m), drops(base)
    if x is None or y is None:
        return None
    return [(x[:, d], y[:, d]) for d in range(len(datasets))]


def _compare(data: Collected, m: str, base: str, attacks: list[str], datasets: list[str]) -> dict:
    """Every comparison of the module docstring for method m against `base` over `datasets` (one dataset:
    Welch's test; several: pooled)."""
    entry: dict = {}
    for label, names in (("clean", ["clean"]), ("attacked", attacks)):
        if names and (groups := _strata(data, m, base, names, datasets)):
            entry[label] = _entry(groups)
    if attacks and (groups := _drops(data, m, base, attacks, datasets)):
        entry["drop"] = _entry(groups)
    per_attack = {name: _entry(groups, level) | {"level": level} for name, level in _singles(data)
                  if (groups := _strata(data, m, base, [name], datasets))}
    if per_attack:
        entry["per_attack"] = per_attack
    return entry


def _singles(data: Collected) -> list[tuple[str, float]]:
    """(evaluation, confidence level) of each attack compared on its own: at every eps of the store the paper's
    four attacks (every attack there, where it has none of them) and the worst case, each CI corrected for the
    contrasts at its eps (Bonferroni: a reading of one radius looks at all of them)."""
    out = []
    for eps in sorted({e for _, a, e in data.evaluations if a != "clean"}):
        here = [(n, a) for n, a, e in data.evaluations if a not in ("clean", WORST) and abs(e - eps) < 1e-12]
        group = [n for n, a in here if a in paper.PAPER_ATTACKS] or [n for n, _ in here]
        worst = evaluation_name(WORST, eps)
        if len(group) > 1 and any(n == worst for n, _, _ in data.evaluations):
            group.append(worst)
        out += [(n, 1 - 0.05 / len(group)) for n in group]
    return out


def compare(data: Collected, attacks: list[str]) -> dict:
    """{"against": the baseline, "attacks": the pooled ones, "methods": {method: {"datasets", "per_dataset",
    "pooled"}}} for every other undefended method on the datasets it shares with the baseline; `attacks`: the
    evaluations pooled as "under attack" (report.per_dataset_attacks: the paper's four at the table eps)."""
    base = _baseline(data)
    out: dict = {"against": base, "attacks": attacks, "methods": {}}
    if base is None:
        return out
    for m in data.cells:
        if m == base or data.methods[m]["defense"] != "none":
            continue
        datasets = [d for d in data.datasets if d in data.cells[m] and d in data.cells[base]]
        if not datasets:
            continue
        out["methods"][m] = {"datasets": datasets,
                             "per_dataset": {d: _compare(data, m, base, attacks, [d]) for d in datasets},
                             "pooled": _compare(data, m, base, attacks, datasets) if len(datasets) > 1 else {}}
    return out


def _interval(e: dict) -> str:
    return f"{e['value']:+.2f} [{e['low']:+.2f}, {e['high']:+.2f}]"


def _relative(e: dict) -> str:
    r = e.get("relative")
    return f"{100 * r['value']:+.1f}% [{100 * r['low']:+.1f}, {100 * r['high']:+.1f}]" if r else "-"


def _scopes(entry: dict) -> list[tuple[str, dict]]:
    """(row label, comparisons) of one algorithm: each dataset, then the pooled row where there are several."""
    scopes = [(d, entry["per_dataset"][d]) for d in entry["datasets"]]
    if entry["pooled"]:
        scopes.append((f"pooled over {len(entry['datasets'])} datasets", entry["pooled"]))
    return scopes


def render(compared: dict, data: Collected) -> str:
    base, methods = compared["against"], compared["methods"]
    caption = protocol_caption(data.protocol)
    if not methods:
        return ("No undefended algorithm besides " + (base or "none") + " shares a dataset with it: nothing to "
                "compare. " + caption + "\n")
    attacks = ", ".join(compared["attacks"]) or "none"
    lines = [f"Each undefended algorithm against undefended {base}, over seeds (the seeds the independent units). "
             f"clean and attacked ({attacks} pooled: a seed's score is its mean over them): mean(algorithm) - "
             f"mean({base}) with Welch's 95% CI. drop: per seed its attacked score minus its clean score, and the "
             f"algorithm's drop minus {base}'s with Welch's 95% CI; above 0 the algorithm loses less under attack. "
             "Pooled over several datasets: each side's level is the mean over datasets of its seeds' means, the "
             "CI Satterthwaite's over the datasets' Welch parts, and the relative change with Fieller's 95% CI. "
             "'higher' / 'lower' only where the CI excludes 0. " + caption, ""]
    header = ("| algorithm | dataset | runs | clean: algorithm / " + base + " | difference [95% CI] | shown | "
              "attacked: algorithm / " + base + " | difference [95% CI] | shown | drop: algorithm / " + base +
              " | difference [95% CI] | shown |")
    rows = []
    for m, entry in methods.items():
        for scope, e in _scopes(entry):
            cells = []
            for label in ("clean", "attacked", "drop"):
                c = e.get(label)
                cells += ([f"{c['x']:.2f} / {c['y']:.2f}", _interval(c["difference"]), c["shown"]] if c
                          else ["-"] * 3)
            runs = next((e[k]["runs"] for k in ("clean", "attacked") if k in e), "-")
            rows.append(f"| {m} | {scope} | {runs} | " + " | ".join(cells) + " |")
    lines += ["## Clean, under attack, and the drop", "", header, "|---|---|---:|" + "---|" * 9, *rows]
    pooled = [(m, e["pooled"]) for m, e in methods.items() if e["pooled"]]
    if pooled:
        lines += ["", "## Pooled: the relative change, algorithm / " + base + " - 1 [Fieller 95% CI]", "",
                  "| algorithm | datasets | clean | attacked |", "|---|---|---|---|"]
        lines += [f"| {m} | {', '.join(methods[m]['datasets'])} | " + " | ".join(
            _relative(e[k]) if k in e else "-" for k in ("clean", "attacked")) + " |" for m, e in pooled]
    per_attack = [(m, scope, name, c) for m, entry in methods.items() for scope, e in _scopes(entry)
                  for name, c in e.get("per_attack", {}).items()]
    if per_attack:
        lines += ["", "## Per attack, at every eps", "",
                  f"Each of the paper's attacks and the worst case on its own, at each eps: mean(algorithm) - "
                  f"mean({base}) over seeds, with the CI corrected for the k contrasts at that eps (Bonferroni: "
                  "each at 1 - 0.05 / k, the level column); 'higher' / 'lower' only where it excludes 0.", "",
                  f"| algorithm | dataset | attack | algorithm / {base} | difference [corrected CI] | level | "
                  "shown (corrected) |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {m} | {scope} | {name} | {c['x']:.2f} / {c['y']:.2f} | {_interval(c['difference'])} | "
                  f"{100 * c['level']:.4g}% | {c['shown']} |" for m, scope, name, c in per_attack]
    return "\n".join(lines) + "\n"
