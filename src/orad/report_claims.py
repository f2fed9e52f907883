"""`claims.md`: each claim of the paper's Section 5 about TD3+BC, checked against a store, by tests whose units are
the seeds.

The claims, in the paper's order, all at its eps (0.05) and over its four attacks:
  1. every attack lowers the score (IQM over the nine datasets: random -18%, actor -39%, critic -57%, robust
     critic -63%);
  2. the attacks rank robust critic > critic > actor > random (in strength, i.e. lowest score first);
  3. both defenses raise the score under attack (actor +11%, critic +10%), and the actor defense the most;
  4. the actor defense beats the baseline under attack on every dataset type;
  5. the critic defense does not improve on expert or medium-replay data, and does on medium-expert;
  6. (the abstract) the defenses improve the policy in clean environments too.
"Under attack" pools the four attacks: each (attack, dataset) is a task. The text does not say what it pooled;
this is the reading closest to its Figure 2 ("evaluated with various attacks").

Each comparison is made twice. The verdict's test is over seeds (stats.compare_over_seeds): each side's level is
the mean over datasets of its seeds' mean scores (a seed's score on a dataset: its mean over the pooled tasks
there), x - y with a t interval built from the seeds' variances (Welch's per dataset for two methods, the paired
t test for two evaluations of the same runs), x / y - 1 with Fieller's interval. Beside it, the paper's own
statistic: IQMs with stratified-bootstrap CIs (stats.compare_iqm). The bootstrap is not the verdict's test:
over 3 seeds it spans only the seeds' range (~75% coverage of a 3-seed mean), where the t interval covers ~95%.

Verdict rules, so a reader can check each one from the numbers in the table (a comparison with fewer than
MIN_RUNS runs per dataset on either side is inconclusive: one run has no spread):
  "A lower than B" (or higher): reproduced when the CI over seeds of A - B lies entirely below 0 (above);
      not reproduced when it lies entirely on the other side; inconclusive when it holds 0.
  "A does not improve over B": reproduced when the CI over seeds of the relative change lies entirely below
      +2% (no gain beyond noise-level); not reproduced when the CI of the difference lies entirely above 0;
      else inconclusive (with few seeds, the usual outcome: absence of a gain is hard to show).
  A claim made of several comparisons (the ranking; "every dataset type") is reproduced when all of them are,
  not reproduced when any is, else inconclusive.
Separately, each row says whether the paper's own relative change lies inside orad's CI of it, like with like:
the text's figure (an IQM ratio over all nine datasets; claims 1-3 only) against orad's IQM CI, and the same
change computed from the appendix's per-dataset means over exactly the datasets the row covers (a ratio of
means, as the appendix gives no per-run scores) against orad's CI over seeds, which is a ratio of means too.
The direction is what carries over from D4RL's datasets and 500k steps to orad's; the size need not.
A claim is only checked over datasets every method involved has; rows say how many of the paper's nine.
"""

from __future__ import annotations

from orad import paper, stats
from orad.report_data import (MIN_RUNS, NO_CHANGE, Collected, dataset_type, evaluation_name, percent,
                              per_dataset, pooled_matrix, protocol_caption, score_matrix)

NULL_CLAIM = "no gain"


def _direction(difference: stats.Estimate, sense: str) -> str:
    """Verdict for 'x lower than y' (sense 'lower') or 'x higher than y' (sense 'higher')."""
    below, above = difference.high < 0, difference.low > 0
    if sense == "lower":
        return "reproduced" if below else "not reproduced" if above else "inconclusive"
    if sense == "higher":
        return "reproduced" if above else "not reproduced" if below else "inconclusive"
    raise ValueError(sense)


def _no_gain(comparison: stats.SeedComparison) -> str:
    if comparison.difference.low > 0:
        return "not reproduced"
    if comparison.relative is not None and comparison.relative.high < NO_CHANGE:
        return "reproduced"
    return "inconclusive"


def paper_same_datasets(x: tuple[str, tuple[str, ...]], y: tuple[str, tuple[str, ...]],
                        datasets: list[str]) -> float | None:
    """The paper's relative change of x over y from its appendix means over `datasets`: each side a
    (defense, evaluations) pair, its level the mean over those datasets and evaluations (pooled attacks
    weigh each attack x dataset equally, as orad's level over seeds does). None when the appendix lacks a dataset."""
    def level(defense: str, evaluations: tuple[str, ...]) -> float | None:
        means = paper.appendix_mean(defense, datasets)
        return None if means is None else sum(means[e] for e in evaluations) / len(evaluations)
    top, bottom = level(*x), level(*y)
    return None if top is None or bottom is None else top / bottom - 1


def combine(verdicts: list[str]) -> str:
    if verdicts and all(v == "reproduced" for v in verdicts):
        return "reproduced"
    if "not reproduced" in verdicts:
        return "not reproduced"
    return "inconclusive"


def _td3bc_methods(data: Collected) -> dict[str, str]:
    """{defense: method} for TD3+BC undefended and each defense trained with the paper's example attack."""
    found = {}
    for method, meta in data.methods.items():
        if meta["algo"] != "td3bc" or "; " in method:  # a defense made with other conventions: not the paper's
            continue
        if meta["defense"] == "none" or meta["training_attack"] == meta["defense"]:
            found.setdefault(meta["defense"], method)
    return found


def check(data: Collected, reps: int) -> dict:
    """{"claims": [...], "not_checked": [...]}: each claim with its comparisons (numbers and verdicts)."""
    out: dict = {"claims": [], "not_checked": []}
    methods = _td3bc_methods(data)
    if "none" not in methods:
        out["not_checked"].append("every claim: the store has no undefended TD3+BC runs")
        return out
    eps = paper.PAPER_EPS
    four = paper.PAPER_ATTACKS
    attacked = [evaluation_name(a, eps) for a in four]
    text = paper.text()
    base = data.cells[methods["none"]]
    have = lambda *ms: [d for d in text["datasets"] if all(d in data.cells[m] for m in ms)]  # noqa: E731

    def row(label, x, y, paired, sense, paper_change, datasets, same, of=len(text["datasets"])):
        """`same`: the ((defense, evaluations), (defense, evaluations)) the row compares, for the paper's
        same-datasets change."""
        if x is None or y is None:
            return None
        c = stats.compare_iqm(x, y, paired, reps=reps)
        if min(x.shape[0], y.shape[0]) < MIN_RUNS:  # one run per dataset: no spread, so no test and no verdict
            seeds, verdict = None, "inconclusive"
        else:
            seeds = stats.compare_over_seeds(per_dataset(x, y, len(datasets)), paired)
            verdict = _no_gain(seeds) if sense == NULL_CLAIM else _direction(seeds.difference, sense)

        def within(change, interval):  # does orad's CI of the relative change hold the paper's?
            return None if change is None or interval is None else interval.low <= change <= interval.high

        same_change = paper_same_datasets(*same, datasets)
        return {"comparison": label, "expects": sense, "x": c.x, "y": c.y, "difference": c.difference.as_dict(),
                "relative": c.relative.as_dict() if c.relative else None,
                "seeds": None if seeds is None else {
                    "x": seeds.x, "y": seeds.y, "difference": seeds.difference.as_dict(),
                    "relative": seeds.relative.as_dict() if seeds.relative else None, "freedom": seeds.freedom},
                "paper_change": paper_change, "paper_inside": within(paper_change, c.relative),
                "paper_same_datasets": same_change,
                "paper_same_inside": within(same_change, seeds.relative if seeds else None), "verdict": verdict,
                "datasets": len(datasets), "of": of, "runs": [int(x.shape[0]), int(y.shape[0])]}

    def claim(number, statement, rows):
        rows = [r for r in rows if r is not None]
        if not rows:
            out["not_checked"].append(f"claim {number} ({statement}): the store lacks the runs or evaluations")
            return
        out["claims"].append({"number": number, "statement": statement, "rows": rows,
                              "verdict": combine([r["verdict"] for r in rows])})

    p = text["attacks"]
    nine = have(methods["none"])

    def paired(a, b):  # the undefended runs under evaluations a and b, row by row the same runs
        both = pooled_matrix(base, [a, b], nine)
        return (None, None) if both is None else (both[:, :len(nine)], both[:, len(nine):])

    claim(1, "every attack lowers TD3+BC's score", [
        row(f"{a} vs clean", *paired(evaluation_name(a, eps), "clean"), True, "lower",
            p[a] / p["clean"] - 1, nine, (("none", (a,)), ("none", ("clean",))))
        for a in ("random", "actor", "critic", "robust_critic")] if nine else [])
    order = ("robust_critic", "critic", "actor", "random")  # strongest first: lowest score first
    claim(2, "attack strength: robust critic > critic > actor > random", [
        row(f"{a} vs {b}", *paired(evaluation_name(a, eps), evaluation_name(b, eps)), True, "lower",
            p[a] / p[b] - 1, nine, (("none", (a,)), ("none", (b,))))
        for a, b in zip(order, order[1:])] if nine else [])

    u, stated = text["under_attack"], text["under_attack_stated_change"]
    rows3 = []
    for defense in ("actor", "critic"):
        if defense in methods:
            both = have(methods["none"], methods[defense])
            rows3.append(row(f"{defense} defense vs TD3+BC, under attack",
                             pooled_matrix(data.cells[methods[defense]], attacked, both), pooled_matrix(base, attacked, both),
                             False, "higher", stated[defense], both,
                             ((defense, four), ("none", four))) if both else None)
    if {"actor", "critic"} <= methods.keys():
        both = have(methods["actor"], methods["critic"])
        rows3.append(row("actor defense vs critic defense, under attack",
                         pooled_matrix(data.cells[methods["actor"]], attacked, both),
                         pooled_matrix(data.cells[methods["critic"]], attacked, both), False, "higher",
                         u["actor"] / u["critic"] - 1, both,
                         (("actor", four), ("critic", four))) if both else None)
    claim(3, "both defenses raise the score under attack (actor +11%, critic +10%), the actor defense the most",
          rows3)
    if out["claims"] and out["claims"][-1]["number"] == 3:
        out["claims"][-1]["note"] = (
            f"The paper's text column holds its stated +11% and +10%; its stated IQMs give +"
            f"{100 * (u['actor'] / u['none'] - 1):.1f}% ({u['actor']}/{u['none']}) and +"
            f"{100 * (u['critic'] / u['none'] - 1):.1f}% ({u['critic']}/{u['none']}), and "
            f"{100 * (u['actor'] / u['critic'] - 1):+.1f}% for actor against critic defense.")

    def by_type(defense):
        both = have(methods["none"], methods[defense]) if defense in methods else []
        return {t: [d for d in both if dataset_type(d) == t] for t in ("expert", "medium-expert", "medium-replay")}

    if "actor" in methods:
        claim(4, "the actor defense beats TD3+BC under attack on every dataset type", [
            row(f"actor defense vs TD3+BC on {t}, under attack", pooled_matrix(data.cells[methods["actor"]], attacked, ds),
                pooled_matrix(base, attacked, ds), False, "higher", None, ds,
                (("actor", four), ("none", four)), 3) if ds else None
            for t, ds in by_type("actor").items()])
    else:
        out["not_checked"].append("claim 4 (the actor defense on every dataset type): the store has no actor "
                                  "defense trained with the actor attack")
    if "critic" in methods:
        types = by_type("critic")
        claim(5, "the critic defense does not improve on expert or medium-replay data, and does on medium-expert", [
            row(f"critic defense vs TD3+BC on {t}, under attack", pooled_matrix(data.cells[methods["critic"]], attacked, ds),
                pooled_matrix(base, attacked, ds), False, "higher" if t == "medium-expert" else NULL_CLAIM, None, ds,
                (("critic", four), ("none", four)), 3)
            if ds else None for t, ds in types.items()])
    else:
        out["not_checked"].append("claim 5 (the critic defense per dataset type): the store has no critic defense "
                                  "trained with the critic attack")
    claim(6, "the defenses also improve TD3+BC in clean environments", [
        row(f"{d} defense vs TD3+BC, clean", score_matrix(data.cells[methods[d]], "clean", ds),
            score_matrix(base, "clean", ds), False, "higher", None, ds, ((d, ("clean",)), ("none", ("clean",))))
        if (ds := have(methods["none"], methods[d]))
        else None for d in ("actor", "critic") if d in methods])
    for claim_ in out["claims"]:
        claim_["partial"] = any(r["datasets"] < r["of"] for r in claim_["rows"])
    return out


def _number(value: float) -> str:
    return f"{value:.1f}"


def _percent_tenths(change: float) -> str:  # the 'no gain' rule compares the change over seeds with +2%
    return percent(change, digits=1)


def _yes_no(inside: bool | None) -> str:
    return "-" if inside is None else ("yes" if inside else "no")


def _interval(e: dict | None, form=_number) -> str:
    return "-" if e is None else f"{form(e['value'])} [{form(e['low'])}, {form(e['high'])}]"


def render(checked: dict, data: Collected) -> str:
    parts = ["# The paper's claims about TD3+BC, checked against this store", "",
             protocol_caption(data.protocol), "",
             "Each row compares x with y twice. Over seeds (the verdict's test): each side's level is the mean over "
             "the row's datasets of its seeds' mean scores there (a seed's score on a dataset: its mean over the "
             "pooled attacks; so the level is rliable's mean aggregate over the row's tasks), x - y with a 95% t "
             "CI whose units are the seeds (Welch's per dataset, or the paired t test where x and y are the same "
             "runs scored two ways; combined over datasets with Welch-Satterthwaite's degrees of freedom), and x's "
             "relative change with Fieller's 95% CI. By IQM (the paper's statistic): IQM of x and of y, x - y and "
             "the relative change "
             "with 95% stratified-bootstrap CIs. The paper's change is given twice: as its text states it (IQM over "
             "all nine datasets; claims 1-3 only), checked against orad's IQM CI, and from its appendix means over "
             "the row's own datasets (a ratio of means of per-dataset means: the like-for-like comparison while a "
             "store is partial, and the only one per dataset type), checked against orad's CI over seeds. Under "
             f"attack = the paper's four attacks at eps {paper.PAPER_EPS} pooled (each attack x dataset a task).", "",
             "Rules, applied to the CIs over seeds: 'x lower/higher than y' is reproduced when the CI of x - y lies "
             "entirely below/above 0, not reproduced when entirely on the other side, else inconclusive. 'No gain' "
             f"is reproduced when the CI of the relative change lies below +{100 * NO_CHANGE:.0f}%, not reproduced "
             "when the CI of x - y lies above 0, else inconclusive. A claim is reproduced when all its rows are, "
             "not reproduced when any row is. Why over seeds: the seeds are the independent units, and a "
             "percentile bootstrap over 3 of them spans only their range (a 3-seed mean's covers ~75% of the "
             "time; the t interval ~95%: benchmarks/interval_coverage.py, tests/test_stats.py).", ""]
    for c in checked["claims"]:
        partial = " (on fewer datasets than the paper's: provisional)" if c["partial"] else ""
        parts += [f"## Claim {c['number']}: {c['statement']} -- **{c['verdict']}**{partial}", ""]
        if c.get("note"):
            parts += [c["note"], ""]
        parts += ["| comparison | expects | mean x | mean y | x - y over seeds [95% CI] | relative [95% CI, Fieller] "
                  "| IQM x | IQM y | IQM x - y [95% bootstrap CI] | IQM relative [95% CI] "
                  "| paper, text (9 datasets) | inside the IQM CI | paper, same datasets | inside the seeds' CI "
                  "| datasets | runs per dataset (x / y) | verdict |",
                  "|---|---|---:|---:|---|---|---:|---:|---|---|---:|---|---:|---|---:|---:|---|"]
        for r in c["rows"]:
            seeds = r["seeds"] or {}
            expects = {"lower": "x < y", "higher": "x > y", NULL_CLAIM: "x not above y"}[r["expects"]]
            cells = [r["comparison"], expects,
                     _number(seeds["x"]) if seeds else "-", _number(seeds["y"]) if seeds else "-",
                     _interval(seeds.get("difference")), _interval(seeds.get("relative"), _percent_tenths),
                     _number(r["x"]), _number(r["y"]), _interval(r["difference"]), _interval(r["relative"], percent),
                     percent(r["paper_change"]), _yes_no(r["paper_inside"]),
                     percent(r["paper_same_datasets"]), _yes_no(r["paper_same_inside"]),
                     f"{r['datasets']} of {r['of']}",
                     f"{r['runs'][0]} / {r['runs'][1]}", r["verdict"]]
            parts.append("| " + " | ".join(cells) + " |")
        parts.append("")
    if checked["not_checked"]:
        parts += ["## Not checked", ""] + [f"- {line}" for line in checked["not_checked"]] + [""]
    return "\n".join(parts)
