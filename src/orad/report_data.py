"""What a report is made of: a results store read into cells (method x dataset -> per-seed scores per
evaluation), the protocol every table and figure states, and the score matrices and aggregates that
report.py (tables, summary.json), report_figures.py and report_paper.py draw from (see report.py)."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orad import stats
from orad.attacks import ATTACKS
from orad.defenses import CONVENTIONS, LEGACY_CONVENTIONS
from orad.experiments.spec import LEGACY_PROTOCOL
from orad.algos import ALGORITHMS
from orad.errors import ConfigError
from orad.experiments.store import Store


TITLES = {name: algo.title for name, algo in ALGORITHMS.items()}  # in the registry's order
PAPER_EPS = 0.05
MIN_RUNS = 2  # fewer runs per dataset than this: no spread over runs, so no CI and no verdict from one


def method_name(config: dict) -> str:
    """'TD3+BC', 'TD3+BC + critic defense (critic)'; a defense trained with conventions other than the
    defaults (orad.defenses) says which, so runs made differently are never pooled."""
    title = TITLES.get(config["algo"], config["algo"])
    if config["defense"] == "none":
        return title
    notes = convention_notes(config)
    return f"{title} + {config['defense']} defense ({config['training_attack']}{'; ' + ', '.join(notes) if notes else ''})"


def convention_notes(config: dict) -> list[str]:
    """The non-default defense conventions of a store row's config that change its training."""
    from orad.algos import get_algorithm

    used = {k: config.get(k, LEGACY_CONVENTIONS[k]) for k in CONVENTIONS}
    notes = []
    if config["defense"] == "critic" and used["critic_reduce"] == "sum":
        notes.append("twin sum")
    if used["clean_target"] == "through":
        notes.append("clean side trained")
    if (config["training_attack"] == "actor" and used["actor_divergence"] == "squared_distance"
            and get_algorithm(config["algo"]).actor_divergence != "squared_distance"):
        notes.append("squared-distance actor attack")
    return notes


def evaluation_name(attack: str, eps: float) -> str:
    return "clean" if attack == "clean" else f"{attack}@{eps:g}"


def dataset_type(dataset: str) -> str:
    """'walker2d-medium-replay' -> 'medium-replay'; a path's file stem otherwise."""
    name = Path(dataset).stem
    return name.split("-", 1)[1] if "-" in name else name


@dataclass
class Cell:
    """One method on one dataset at one lambda (in `Collected.cells`: the lambda the report selected)."""

    lam: float
    scores: dict  # {evaluation name: {seed: normalized score}}
    runs: dict = field(default_factory=dict)  # {seed: {"wall_clock_s", "updates_per_s", "steps", "curve", "machine"}}

    def mean_std(self, name: str) -> dict:
        """Mean and std (ddof 0, numpy's default) over seeds of one evaluation, as per_task.md and lambda.md
        show them, with the number of runs."""
        values = np.array(list(self.scores[name].values()))
        return {"mean": float(values.mean()), "std": float(values.std()), "runs": len(values)}


@dataclass
class Collected:
    cells: dict  # {method: {dataset: Cell}}
    evaluations: list  # [(name, attack, eps)], clean first
    datasets: list
    select: str
    methods: dict = field(default_factory=dict)  # {method: {"algo", "defense", "training_attack"}}
    protocol: dict = field(default_factory=dict)  # how the numbers were made (see `_protocol`)
    lambdas: dict = field(default_factory=dict)  # {method: {dataset: {lambda: Cell}}}: every finished lambda
    filling: list = field(default_factory=list)  # the methods of `cells` with runs still to finish in the store

    @property
    def attacks(self) -> list[str]:
        return list(dict.fromkeys(a for _, a, _ in self.evaluations if a != "clean"))

    @property
    def table_eps(self) -> float | None:
        radii = sorted({e for _, a, e in self.evaluations if a != "clean"})
        if not radii:
            return None
        return PAPER_EPS if any(abs(e - PAPER_EPS) < 1e-12 for e in radii) else radii[0]

    @property
    def attacked_evaluations(self) -> list[str]:
        """The table eps's attacks, each once (not worst@eps, which is made of them)."""
        return [n for n in self.table_evaluations if n != "clean" and not n.startswith(WORST + "@")]

    @property
    def table_evaluations(self) -> list[str]:
        eps = self.table_eps
        return [n for n, a, e in self.evaluations if a == "clean" or abs(e - eps) < 1e-12]


def _builds_per_name(store_path, configs: list[dict]) -> dict[str, int]:
    """{dataset: how many builds of it the runs trained on}, for the names with more than one build of the same
    zoo entry: the builder is deterministic on one machine, but its bytes depend on the CPU (float rounding
    differs between instruction sets and the simulation amplifies it), so a campaign spread over machines holds
    several equivalent draws of one protocol, named in the caption. A name whose runs trained on data from
    different zoo entries (an earlier zoo's build and today's) or on different files is refused: pooling them
    would report two behaviour policies as one dataset."""
    builds: dict = defaultdict(dict)  # dataset -> sha256 -> its (zoo version, zoo digest); a digest may be unrecorded
    for config in configs:
        if data := config["data"]:
            builds[config["dataset"]][data["sha256"]] = (data.get("zoo_version"), data.get("zoo_digest"))
    for dataset, found in sorted(builds.items()):
        entries = set(found.values())
        if len(found) > 1 and (len(entries) > 1 or None in {digest for _, digest in entries}):
            versions = ", ".join(f"{'zoo v' + str(v) if v else 'a file'} (sha256 {sha[:12]})"
                                 for sha, (v, _) in sorted(found.items(), key=lambda item: str(item[1]) + item[0]))
            raise ConfigError(f"{store_path}: the runs on {dataset} trained on {len(found)} different builds of it "
                              f"({versions}); report them from separate stores")
    return {dataset: len(found) for dataset, found in sorted(builds.items()) if len(found) > 1}


SELECTIONS = ("paper", "first-seed", "fixed")


def collect(store_path: str | Path, select: str = "paper", lam: float | None = None) -> Collected:
    """Every finished run's evaluations, grouped by method and dataset, after lambda selection: "paper" (the
    best mean under attack), "first-seed" (chosen on seed 0, which is then left out) or "fixed" (every defended
    method at `lam`, a preset's single weight; a cell not trained at it is left out and named in the caption).
    Every finished lambda stays in `Collected.lambdas` (lambda.md)."""
    if select not in SELECTIONS:
        raise ConfigError(f"unknown lambda selection {select!r}; valid: {', '.join(SELECTIONS)}")
    if (select == "fixed") != (lam is not None):
        raise ConfigError("a fixed lambda selection needs its lambda, and only it takes one (--lambda L alone, "
                          "without --select)")
    if not Path(store_path).is_file():
        raise ConfigError(f"{store_path}: no such results store")
    store = Store(store_path, read_only=True)  # a report never changes the store it reads
    try:
        with store.snapshot():  # one moment of a store a sweep may be writing: runs and evaluations agree
            every_run = store.runs()
            evals = store.evals()
    finally:
        store.close()
    runs = {r["key"]: r for r in every_run if r["status"] == "done"}
    configs = {r["key"]: json.loads(r["config"]) for r in every_run}  # parsed once: each run has ~13 evaluations
    cell_of = {key: (method_name(c), c["dataset"], c["lam"]) for key, c in configs.items()}
    unfinished = _unfinished_cells(every_run, cell_of)
    # by_lam[method][dataset][lam] = Cell for that lambda
    by_lam: dict = defaultdict(lambda: defaultdict(dict))
    evaluations: dict = {}
    meta: dict = {}
    used_runs, used_evals = [], []
    for row in evals:
        run = runs.get(row["run_key"])
        if run is None:
            continue
        if cell_of[run["key"]] in unfinished:
            continue
        config, method = configs[run["key"]], cell_of[run["key"]][0]
        meta[method] = {k: config[k] for k in ("algo", "defense", "training_attack")}
        used_runs.append({**config, "data": json.loads(run.get("data") or "null")})
        used_evals.append(row)
        name = evaluation_name(row["attack"], row["eps"])
        evaluations[name] = (name, row["attack"], 0.0 if row["attack"] == "clean" else row["eps"])
        cell = by_lam[method][config["dataset"]].setdefault(config["lam"], Cell(config["lam"], {}))
        cell.scores.setdefault(name, {})[config["seed"]] = row["normalized_mean"]
        cell.runs[config["seed"]] = {"wall_clock_s": run["wall_clock_s"], "updates_per_s": run["updates_per_s"],
                                     "steps": config["steps"], "curve": json.loads(run.get("curve") or "[]"),
                                     "machine": run.get("machine")}
    if not by_lam:
        waiting = f" ({len(unfinished)} method x dataset cells still have runs to finish)" if unfinished else ""
        raise ConfigError(f"{store_path}: no method has every run of a dataset finished and evaluated yet{waiting}")
    builds_per_name = _builds_per_name(store_path, used_runs)
    order = ["clean", *ATTACKS, WORST]  # the paper's order: random, critic, robust critic, actor
    ordered = sorted(evaluations.values(), key=lambda e: (order.index(e[1]) if e[1] in order else len(order), e[2]))
    attacked = [n for n, a, _ in ordered if a != "clean"]
    # the worst case of every lambda's cell, not only the selected one's (lambda.md compares them)
    ordered += _add_worst_case({(m, d, x): {d: cell} for m, ds in by_lam.items() for d, lams in ds.items()
                                for x, cell in lams.items()}, ordered)

    cells: dict = defaultdict(dict)
    not_at_lambda, only_seed_0 = [], []
    for method, datasets in by_lam.items():
        for dataset, lams in datasets.items():
            def merit(x):
                chosen_on = attacked or [n for n, _, _ in ordered]
                values = [v for n in chosen_on for s, v in lams[x].scores.get(n, {}).items()
                          if select != "first-seed" or s == 0]
                return np.mean(values) if values else -np.inf

            if select == "fixed" and meta[method]["defense"] != "none":
                if lam not in lams:
                    not_at_lambda.append(f"{method} on {dataset} (trained at lambda "
                                         f"{', '.join(f'{x:g}' for x in sorted(lams))})")
                    continue
                best = lams[lam]
            else:
                best = lams[max(lams, key=merit)]
            if select == "first-seed":
                if not set(best.runs) - {0}:  # seed 0 chose the lambda: reporting it would report the choice
                    only_seed_0.append(f"{method} on {dataset}")
                    continue
                best = Cell(best.lam, {n: {s: v for s, v in seeds.items() if s != 0} for n, seeds in best.scores.items()},
                            {s: r for s, r in best.runs.items() if s != 0})
            cells[method][dataset] = best
    if not cells and select == "first-seed":
        raise ConfigError(f"{store_path}: --select first-seed chooses each lambda on seed 0 and reports the other "
                          f"seeds, but only seed 0 has finished for " + "; ".join(sorted(only_seed_0)))
    if not cells:
        raise ConfigError(f"{store_path}: no finished cell was trained at lambda {lam:g}: "
                          + "; ".join(not_at_lambda))
    algos = list(TITLES)
    methods = sorted(cells, key=lambda m: (next((i for i, a in enumerate(algos) if TITLES[a] == m.split(" + ")[0]),
                                                 len(algos)), " + " in m, m))
    datasets = sorted({d for ds in cells.values() for d in ds})
    protocol = _protocol(used_runs, used_evals, datasets, select)
    if select == "fixed":
        protocol["lambda_fixed"] = lam
    if not_at_lambda:
        protocol["not_at_lambda"] = sorted(not_at_lambda)
    if only_seed_0:
        protocol["only_seed_0"] = sorted(only_seed_0)
    partly_done = {cell: count for cell, count in sorted(unfinished.items()) if count[0]}
    if partly_done:  # the cells a reader could expect here and will not find (those with no run done are not)
        protocol["left_out"] = [f"{m} on {d}{f' at lambda {lam:g}' if lam else ''} ({done} of {total} runs done)"
                                for (m, d, lam), (done, total) in partly_done.items()]
    unequal = _unequal_seeds(cells, methods)
    if unequal:
        protocol["unequal_seeds"] = unequal
    if builds := {d: n for d, n in builds_per_name.items() if d in datasets}:
        protocol["builds_per_dataset"] = builds
    lambdas = {m: {d: dict(sorted(lams.items())) for d, lams in sorted(by_lam[m].items())}
               for m in [*methods, *sorted(set(by_lam) - set(methods))]}
    filling = [m for m in methods if any(cell[0] == m for cell in unfinished)]
    return Collected({m: cells[m] for m in methods}, ordered, datasets, select, {m: meta[m] for m in methods},
                     protocol, lambdas, filling)


def _unequal_seeds(cells: dict, methods: list[str]) -> list[str]:
    """The methods whose datasets hold different numbers of seeds, in words: an aggregate over several datasets
    is a (seeds, datasets) matrix, so it keeps each dataset's first (lowest) seeds up to the fewest any has
    (score_matrix), and the caption must say so. A preset gives every dataset the same seeds."""
    out = []
    for method in methods:
        counts = {d: len(cells[method][d].runs) for d in sorted(cells[method])}
        if len(set(counts.values())) > 1:
            out.append(f"{method} ({', '.join(f'{d} {n}' for d, n in counts.items())})")
    return out


def _unfinished_cells(every_run: list[dict], cell_of: dict) -> dict:
    """{(method, dataset, lambda): (runs done, runs in the store)} for the cells with a run not done (pending,
    running, failed, or reopened for an evaluation). Such a cell is left out of the report whole: pooling the
    seeds done so far would give a CI of one or two seeds beside cells of three, or (truncating every dataset of an
    aggregate to its fewest seeds) throw away the seeds of the finished ones. `cell_of`: run key -> its cell."""
    counts: dict = defaultdict(lambda: [0, 0])
    for run in every_run:
        count = counts[cell_of[run["key"]]]
        count[0] += run["status"] == "done"
        count[1] += 1
    return {cell: (done, total) for cell, (done, total) in counts.items() if done < total}


WORST = "worst"  # the per-run lowest score over every attack at one eps (SA-DDPG's "strongest attack")


def _add_worst_case(cells: dict, evaluations: list) -> list:
    """Add, for each eps, the evaluation worst@eps: per run (seed), the lowest score over all the attacks the
    store has at that eps, for the runs evaluated under every one of them. Returns the new evaluations."""
    added = []
    for eps in sorted({e for _, a, e in evaluations if a != "clean"}):
        names = [n for n, a, e in evaluations if a != "clean" and e == eps]
        worst_name = evaluation_name(WORST, eps)
        for by_dataset in cells.values():
            for cell in by_dataset.values():
                seeds = set.intersection(*(set(cell.scores.get(n, {})) for n in names))
                if seeds:
                    cell.scores[worst_name] = {s: min(cell.scores[n][s] for n in names) for s in sorted(seeds)}
        if len(names) > 1:
            added.append((worst_name, WORST, eps))
    return added


def _protocol(configs: list[dict], evals: list[dict], datasets: list[str], select: str) -> dict:
    """What a reader needs to compare these numbers with another table: training steps, seeds, evaluation
    episodes, eps and PGD, lambdas and their selection, the datasets' build and the reference scores."""
    from orad.experiments.spec import canonical_protocol

    attacked = [json.loads(r["protocol"]) for r in evals if r["protocol"] and r["attack"] != "clean"]
    canonical = [(r["attack"], json.loads(canonical_protocol(r["attack"], r["protocol"]))) for r in evals]
    divergences: dict = {}  # the actor attack's divergence per algorithm, as stored
    for config, (attack, settings) in zip(configs, canonical):
        if attack == "actor":
            divergences.setdefault(TITLES.get(config["algo"], config["algo"]), set()).add(settings["divergence"])
    steps: dict = {}
    for c in configs:
        steps.setdefault(TITLES.get(c["algo"], c["algo"]), set()).add(c["steps"])
    def provenance(dataset: str) -> str:
        records = {json.dumps(c["data"], sort_keys=True) for c in configs if c["dataset"] == dataset and c["data"]}
        if not records:
            return "not recorded in the store (orad <= 0.2 did not record it)"
        parts = []
        for record in map(json.loads, sorted(records)):
            origin = (f"built from orad zoo v{record['zoo_version']} (D4RL protocol on gymnasium v5)"
                      if "zoo_version" in record else "a file")
            parts.append(f"{origin}, {record['transitions']} transitions, sha256 {record['sha256'][:12]}")
        return "; ".join(parts)

    return {
        "training_steps": {k: sorted(steps[k]) for k in sorted(steps, key=lambda t: (
            list(TITLES.values()).index(t) if t in TITLES.values() else len(TITLES), t))},
        "seeds": sorted({c["seed"] for c in configs}),
        "episodes": sorted({r["episodes"] for r in evals}),
        "eps": sorted({r["eps"] for r in evals if r["attack"] != "clean"}),
        "pgd_steps": sorted({p.get("pgd_steps") for p in attacked if "pgd_steps" in p}),
        "step_size": sorted({str(p.get("step_size")) for p in attacked if "step_size" in p}),
        "actor_attack_divergence": {k: sorted(v) for k, v in divergences.items()},
        "robust_critic_q_r": sorted({settings["q_r"] for attack, settings in canonical if attack == "robust_critic"}),
        "robust_critic_q_r_fit": _q_r_fits_in_words(attacked),
        "lambdas": sorted({c["lam"] for c in configs if c["defense"] != "none"}),
        "lambda_selection": select,
        "datasets": {d: provenance(d) for d in datasets},
        "normalization": "D4RL reference scores (REF_MIN_SCORE / REF_MAX_SCORE of D4RL's v2 datasets)",
    }


def _q_r_fits_in_words(attacked: list[dict]) -> dict[str, str]:
    """{Q_R fit key: the fit in words} for the robust-critic evaluations among `attacked` (stored protocols). A
    store made before protocols named the fit in words (before 2026-12-16) is read by key: a key equal to
    orad's default fit at either length it has used (20k TD steps, then the authors' 150k) is that fit."""
    from orad.attacks import AUXILIARIES

    words = {p["q_r"]: p["q_r_fit"] for p in attacked if "q_r_fit" in p}
    settings = AUXILIARIES["robust_critic"].settings()
    for config in (settings(fit_steps=20_000), settings(fit_steps=150_000)):
        if any(p.get("q_r") == config.key() for p in attacked):
            words.setdefault(config.key(), config.summary())
    return dict(sorted(words.items()))


def protocol_caption(protocol: dict) -> str:
    """One sentence stating the protocol, for every table and figure."""
    if not protocol:
        return ""
    steps = "; ".join(f"{k} {'/'.join(f'{s // 1000}k' for s in v)}" for k, v in protocol["training_steps"].items())
    lams = ", ".join(f"{x:g}" for x in protocol["lambdas"]) or "-"
    selection = f"{protocol['lambda_selection']} selection"
    if "lambda_fixed" in protocol:  # a preset's single weight; lambda.md has the rest
        others = [x for x in protocol["lambdas"] if x != protocol["lambda_fixed"]]
        selection = (f"{protocol['lambda_fixed']:g} fixed for every defense"
                     + (f"; {', '.join(f'{x:g}' for x in others)} only in lambda.md" if others else ""))
    zoo = sorted({v.split(",")[0] for v in protocol["datasets"].values()})
    divergences = "; ".join(f"{k} {'/'.join(v)}" for k, v in protocol.get("actor_attack_divergence", {}).items())
    q_r, in_words = protocol.get("robust_critic_q_r", []), protocol.get("robust_critic_q_r_fit", {})
    q_r_text = ("" if not q_r else " Q_R of the robust critic attack: " + ", ".join(
        "fitted by orad <= 0.2 (its smoothness term was identically 0)" if k == LEGACY_PROTOCOL["robust_critic"]["q_r"]
        else f"fit {k} ({in_words[k]})" if k in in_words else f"fit {k}" for k in q_r) + ".")
    return (f"Protocol: training steps {steps} (the paper: 500k); {len(protocol['seeds'])} seed(s) "
            f"(the paper: 5); {'/'.join(str(e) for e in protocol['episodes'])} evaluation episodes per seed; "
            f"PGD {'/'.join(str(s) for s in protocol['pgd_steps']) or '-'} steps of "
            f"{'/'.join(protocol['step_size']) or '-'} at eps {', '.join(f'{e:g}' for e in protocol['eps']) or '-'}; "
            f"lambda {lams} ({selection}); datasets: {'; '.join(zoo)}; "
            f"normalized with {protocol['normalization']}."
            + (f" Actor attack maximizes: {divergences}." if divergences else "") + q_r_text
            + (" Left out, not trained at lambda " + f"{protocol.get('lambda_fixed', 0):g}: "
               + "; ".join(protocol["not_at_lambda"]) + "." if protocol.get("not_at_lambda") else "")
            + (" Left out, only seed 0 finished (the seed the first-seed selection chooses on, so never reported): "
               + "; ".join(protocol["only_seed_0"]) + "." if protocol.get("only_seed_0") else "")
            + (" Left out until all their runs are done: " + "; ".join(protocol["left_out"]) + "."
               if protocol.get("left_out") else "")
            + (" Seeds differ between datasets for " + "; ".join(protocol["unequal_seeds"]) + ": an aggregate "
               "over several of them uses each dataset's lowest seeds, as many as the fewest has."
               if protocol.get("unequal_seeds") else "")
            + (" Runs on " + ", ".join(f"{d} ({n} builds)" for d, n in protocol["builds_per_dataset"].items())
               + " trained on builds of the same zoo entry made on different CPUs (equal in distribution, not in "
               "bytes: docs/FIDELITY.md)." if protocol.get("builds_per_dataset") else ""))


def _profile_matrices(data, methods: list[str]) -> dict:
    """panel -> method -> (runs, datasets x evaluations) scores for the performance profiles: "clean", and
    "attacked" (every attack at the table eps, a task each); a method lacking any of them is left out."""
    matrices: dict = {}
    for panel, names in {"clean": ["clean"], "attacked": data.attacked_evaluations}.items():
        for method in methods:
            matrix = pooled_matrix(data.cells[method], names, data.datasets)
            if matrix is not None:
                matrices.setdefault(panel, {})[method] = matrix
    return matrices


def pooled_matrix(cells: dict, evaluations: list[str], datasets: list[str]) -> np.ndarray | None:
    """(runs, evaluations x datasets) scores of one method, each (evaluation, dataset) a task, the columns
    evaluation by evaluation over `datasets` (column j is dataset j % len(datasets)); None when a dataset has no
    run with every evaluation. Row i of a dataset's columns is one run: per dataset the seeds holding every
    evaluation, lowest first, as many as the dataset with the fewest has. So a run's scores can be averaged over
    its columns, and two blocks of columns compared run by run (paired)."""
    seeds = []
    for dataset in datasets:
        scores = cells[dataset].scores if dataset in cells else {}
        if not evaluations or any(not scores.get(e) for e in evaluations):
            return None
        seeds.append(sorted(set.intersection(*(set(scores[e]) for e in evaluations))))
    runs = min(len(s) for s in seeds) if seeds else 0
    if runs == 0:
        return None
    return np.array([[cells[d].scores[e][s[i]] for e in evaluations for d, s in zip(datasets, seeds)]
                     for i in range(runs)])


def per_dataset(x: np.ndarray, y: np.ndarray, datasets: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x, y) per dataset, each a run's mean over that dataset's tasks: x and y are blocks of a pooled matrix's
    columns, evaluation by evaluation over the same `datasets` datasets (pooled_matrix), so column j is dataset
    j % datasets. The strata that stats.compare_over_seeds tests over."""
    strata = np.arange(x.shape[1]) % datasets
    return [(x[:, strata == d].mean(axis=1), y[:, strata == d].mean(axis=1)) for d in range(datasets)]


def shown(difference: stats.Estimate, runs: int) -> str:
    """What the CI of a difference shows: a sign only where it excludes 0 (and there are runs to resample)."""
    if runs < MIN_RUNS:
        return "one run: no CI"
    return "higher" if difference.low > 0 else "lower" if difference.high < 0 else "no difference shown"


def score_matrix(cells: dict, evaluation: str, datasets: list[str]) -> np.ndarray | None:
    """(seeds, datasets) scores of one method, or None when a dataset lacks this evaluation."""
    return pooled_matrix(cells, [evaluation], datasets)


_AGGREGATES: dict = {}


def _aggregate(cells: dict, evaluation: str, datasets: list[str], reps: int) -> dict | None:
    """IQM/mean/median with CIs of one method's scores, or None; memoized (tables and figures share them)."""
    matrix = score_matrix(cells, evaluation, datasets)
    if matrix is None:
        return None
    key = (matrix.tobytes(), matrix.shape, reps)
    if key not in _AGGREGATES:
        estimate = stats.aggregate({"m": matrix}, reps=reps)["m"]
        _AGGREGATES[key] = {m: e.as_dict() for m, e in estimate.items()} | {"runs": int(matrix.shape[0])}
    return _AGGREGATES[key]


NO_CHANGE = 0.02  # claims.md's "no gain" rule: the CI of the relative change lies below +2%


def percent(change: float | None, digits: int = 0) -> str:
    """A relative change as the report prints it (+11%; digits=1: +10.8%), '-' where there is none."""
    return "-" if change is None else f"{100 * change:+.{digits}f}%"


def _rows_table(header: list[str], rows: list[list[str]], markdown: bool, caption: str) -> str:
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return caption + "\n\n" + "\n".join(lines) + "\n"
    escape = lambda s: s.replace("%", r"\%").replace("_", r"\_")  # noqa: E731
    lines = [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{l" + "c" * (len(header) - 1) + "}", r"\toprule",
             " & ".join(escape(h) for h in header) + r" \\", r"\midrule"]
    lines += [" & ".join(escape(c) for c in r) + r" \\" for r in rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\caption{" + escape(caption) + "}", r"\end{table}"]
    return "\n".join(lines) + "\n"
