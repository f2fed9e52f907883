"""The seed paper's reported numbers as data (scores.toml), so reports compare with them cell by cell.

    table1_rows()    Table 1: IQM over the three walker2d datasets, per algorithm (undefended), per attack
    appendix_rows()  the appendix's TD3+BC tables: mean and std over 5 seeds per dataset, defense and attack
    text()           the IQMs Section 5's text gives for TD3+BC over the nine datasets (the claims' numbers)

Every number carries the table it comes from (`SOURCES`); see scores.toml for the protocol behind them.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

PAPER_ATTACKS = ("random", "critic", "actor", "robust_critic")  # the appendix's column order after clean
PAPER_EPS = 0.05  # with PGD 5 steps of 0.01
PAPER_STEPS = 500_000
PAPER_SEEDS = 5


@dataclass(frozen=True)
class PaperRow:
    source: str  # key of SOURCES
    algo: str  # td3bc, cql, bcq
    defense: str  # none, critic, actor
    datasets: tuple[str, ...]  # the datasets the statistic is over (one for an appendix row)
    statistic: str  # "iqm" (Table 1) or "mean" (appendix: mean over seeds)
    values: dict  # {"clean" | attack: value}
    std: dict  # {"clean" | attack: std over seeds} (appendix only)


@cache
def _data() -> dict:
    return tomllib.loads((Path(__file__).parent / "scores.toml").read_text())


def sources() -> dict[str, dict]:
    return _data()["sources"]


def table1_rows() -> list[PaperRow]:
    source = sources()["table1"]
    return [PaperRow("table1", row["algo"], row["defense"], tuple(source["datasets"]), "iqm",
                     {k: row[k] for k in ("clean", *PAPER_ATTACKS)}, {}) for row in _data()["table1"]]


def appendix_rows() -> list[PaperRow]:
    names = ("clean", *PAPER_ATTACKS)
    return [PaperRow(row["source"], "td3bc", row["defense"], (row["dataset"],), "mean",
                     dict(zip(names, row["mean"])), dict(zip(names, row["std"]))) for row in _data()["appendix"]]


def appendix_by_dataset() -> dict[tuple[str, str], PaperRow]:
    """The appendix rows by (defense, dataset): each row is of one dataset."""
    return {(r.defense, r.datasets[0]): r for r in appendix_rows()}


def appendix_mean(defense: str, datasets: list[str]) -> dict | None:
    """The paper's mean over `datasets` of its per-dataset TD3+BC means (equal seeds per dataset, so this is
    the mean over all those runs), per evaluation; None if the appendix lacks one of the datasets."""
    rows = {r.datasets[0]: r for r in appendix_rows() if r.defense == defense}
    if not datasets or any(d not in rows for d in datasets):
        return None
    return {k: sum(rows[d].values[k] for d in datasets) / len(datasets) for k in ("clean", *PAPER_ATTACKS)}


def text() -> dict:
    """{"datasets": the nine, "attacks": {evaluation: IQM}, "under_attack": {defense: IQM}} from Section 5."""
    return _data()["text"]
