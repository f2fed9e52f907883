"""src/orad/paper/scores.toml against the seed paper's LaTeX source: every number the reports compare with is
the paper's own, typed without a slip. Runs where the source is on disk (the developers' ../shared/seed/, or
$ORAD_SEED_PAPER naming the file); elsewhere it is skipped and says why."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from orad import paper

ROOT = Path(__file__).resolve().parents[1]


def _source() -> str:
    named = os.environ.get("ORAD_SEED_PAPER")
    candidates = [Path(named)] if named else sorted((ROOT.parent / "shared" / "seed").glob("*"))
    for path in candidates:
        if path.is_file() and "Full experiment score of TD3-BC baseline" in path.read_text(errors="replace"):
            return path.read_text()
    pytest.skip("the seed paper's LaTeX source is not on disk (../shared/seed/ or $ORAD_SEED_PAPER)")


TASKS = {"Walker walk": "walker2d", "Hopper hop": "hopper", "Half Cheetah": "halfcheetah", "MEAN": "mean"}
METHODS = {"TD3BC": "none", "TD3BC+ Critic Defense": "critic", "TD3BC+ Actor Defense": "actor"}
EVALUATIONS = ("clean", *paper.PAPER_ATTACKS)  # the tables' column order: clean, random, critic, actor, robust


def _number_pair(cell: str) -> tuple[float, float]:
    mean, std = re.sub(r"\\textit\{([^}]*)\}", r"\1", cell).split("\\\\")[0].strip().split("+")
    return float(mean), float(std)


def _appendix_tables(source: str) -> dict:
    """{(defense, task-type): {evaluation: (mean, std)}} from the appendix's three tables, typed by caption."""
    appendix = source[source.index("Full experiment score of TD3-BC baseline"):]
    found = {}
    for table in appendix.split(r"\end{table*}")[:3]:
        kind = re.search(r"defenses on ([A-Za-z-]+) dataset", table).group(1).lower()
        task = None
        for line in table.splitlines():
            if m := re.search(r"multirow\{3\}\{\*\}\{([^}]*)\}", line):
                task = TASKS[m.group(1)]
            cells = [c.strip() for c in line.split("&")]
            if len(cells) == 7 and cells[1] in METHODS:
                found[(METHODS[cells[1]], f"{task}-{kind}")] = dict(zip(EVALUATIONS, map(_number_pair, cells[2:])))
    return found


def test_every_appendix_cell_is_the_papers_mean_and_std():
    tables = _appendix_tables(_source())
    rows = {(r.defense, r.datasets[0]): r for r in paper.appendix_rows()}
    per_task = {k: v for k, v in tables.items() if not k[1].startswith("mean-")}
    assert len(per_task) == len(rows) == 27
    for key, cells in per_task.items():
        assert {e: (rows[key].values[e], rows[key].std[e]) for e in EVALUATIONS} == cells, key


def test_the_appendix_mean_rows_are_the_mean_of_its_task_rows():
    """The tables' own MEAN rows: the mean of the three tasks' means, and of their stds (not a std over seeds):
    what orad.paper.appendix_mean computes for the means, to the paper's rounding (each cell to 2 decimals, and
    the mean again: 0.01 at most)."""
    tables = _appendix_tables(_source())
    for defense in METHODS.values():
        for kind in ("expert", "medium-expert", "medium-replay"):
            datasets = [f"{t}-{kind}" for t in ("walker2d", "hopper", "halfcheetah")]
            means = paper.appendix_mean(defense, datasets)
            for e in EVALUATIONS:
                mean, std = tables[(defense, f"mean-{kind}")][e]
                assert means[e] == pytest.approx(mean, abs=0.0101), (defense, kind, e)
                assert sum(tables[(defense, d)][e][1] for d in datasets) / 3 == pytest.approx(std, abs=0.0101)


def test_table1_and_the_texts_iqms_are_the_papers():
    source = _source()
    end = source.index("label{tab:IQMAttackOfflineMethods}")
    table = source[source.rindex(r"\begin{tabular}", 0, end):end]
    names = {"td3bc": "TD3+BC", "cql": "CQL", "bcq": "BCQ"}
    for row in paper.table1_rows():
        line = next(line for line in table.splitlines() if line.startswith(names[row.algo]))
        numbers = [float(x) for x in re.findall(r"(?<![\d.-])(\d+\.\d+)", line)]
        assert numbers == [row.values[e] for e in EVALUATIONS], row.algo
    text = paper.text()
    a = text["attacks"]
    assert (f"-39\\% (0.{a['actor']}/0.{a['clean']}) for Actor Attack, -57\\% (0.{a['critic']}/0.{a['clean']})"
            f" for Critic Attack, and -63\\% (0.{a['robust_critic']}/0.{a['clean']})") in source
    assert f"-18.4\\% (0.{a['random']}/0.{a['clean']})" in source
    u, stated = text["under_attack"], text["under_attack_stated_change"]
    assert (f"+{100 * stated['actor']:.0f}\\% (0.{u['actor']}/0.{u['none']})" in source
            and f"+{100 * stated['critic']:.0f}\\% (0.{u['critic']}/0.{u['none']})" in source)
