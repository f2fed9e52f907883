"""docs/results/check_reports.py (`make check-results`, run by CI): a committed report regenerated from its
store with the selection its summary.json records passes, and a report that differs, lacks a file or keeps one
from an older report fails with the command that brings it up to date. On a real SQLite store and real reports."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from conftest import ROOT, run_cli
from orad.experiments.spec import TrainJob
from orad.experiments.store import Store


def _check_reports():
    spec = importlib.util.spec_from_file_location("check_reports", ROOT / "docs" / "results" / "check_reports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def committed(tmp_path_factory):
    """A repository-like root with `results/`: a store of two undefended and two defended runs, clean scores
    only (a defended method with no attack: the report once divided by the zero attacks), and its report made
    at a fixed lambda (`--lambda 1`), as a publish makes paper-cpu's."""
    root = tmp_path_factory.mktemp("repo")
    (root / "results").mkdir()
    jobs = [TrainJob("td3bc", "hopper-medium", defense, attack, lam, s, 1000)
            for defense, attack, lam in (("none", "", 0.0), ("actor", "actor", 1.0)) for s in (0, 1)]
    store = Store(root / "results" / "results.sqlite")
    store.add_jobs("small", jobs)
    while (job := store.claim()) is not None:
        score = 30.0 + job.seed + (5.0 if job.defense != "none" else 0.0)
        store.record_eval(job.key, "clean", 0.0, 2, score * 30, [score - 1.0, score + 1.0], 0.5)
        store.finish(job.key, 1.0, 1000.0, "nowhere", None)
    store.close()
    done = run_cli("report", "results/results.sqlite", "--out", "results", "--lambda", "1", cwd=root)
    assert done.returncode == 0, done.stderr
    return root


def test_a_report_made_at_a_fixed_lambda_regenerates_with_the_lambda_its_summary_records(committed, capsys):
    check_reports = _check_reports()
    assert check_reports.selection_options(committed / "results") == ["--lambda", "1"]
    assert check_reports.check_folders([Path("results")], root=committed) == 0
    assert "regenerates bit for bit" in capsys.readouterr().out  # regenerated at the default selection, the
    # captions and summary.json would differ ("1 fixed for every defense"), so the recorded lambda is what passed


def test_a_changed_missing_or_leftover_file_fails_and_names_the_command_that_mends_it(committed, tmp_path,
                                                                                       capsys):
    check_reports = _check_reports()
    copy = tmp_path / "results"
    copy.mkdir()
    for path in (committed / "results").iterdir():
        copy.joinpath(path.name).write_bytes(path.read_bytes())
    written = sorted(p.name for p in copy.iterdir() if p.name in check_reports.REPORT_FILES)
    assert "table1.md" in written and "per_task.md" in written
    (copy / "table1.md").write_text((copy / "table1.md").read_text() + "\nedited by hand\n")
    (copy / "per_task.md").unlink()
    leftover = next(n for n in check_reports.REPORT_FILES if n not in written)  # a file this report has none of
    (copy / leftover).write_text("from an older report")

    assert check_reports.check_folders([copy.relative_to(tmp_path)], root=tmp_path) == 1
    err = capsys.readouterr().err
    assert "results/table1.md: differs from the report regenerated from results/results.sqlite" in err
    assert "results/per_task.md: missing (the report writes it)" in err
    assert f"results/{leftover}: left from an older report" in err
    assert "bring it up to date: orad report results/results.sqlite --out results --lambda 1" in err


def test_a_folder_without_a_store_is_named():
    check_reports = _check_reports()
    assert check_reports.check(Path("nowhere"), [], root=ROOT) == ["nowhere: no results.sqlite"]
