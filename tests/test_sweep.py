"""A real local sweep: pinned worker processes, a real SQLite store, SIGKILL of the whole sweep, restart."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from conftest import run_cli

pytestmark = pytest.mark.slow

SPEC = """
name = "tiny"
[train]
algos = ["td3bc"]
datasets = ["{dataset}"]
defenses = ["none", "actor"]
training_attacks = ["default"]
lambdas = [1.0]
seeds = [0, 1]
steps = 400
[eval]
attacks = ["clean", "random"]
eps = [0.05]
episodes = 1
curve_every = 1000
curve_episodes = 1
"""


def _done(store) -> int:
    try:
        with sqlite3.connect(store, timeout=5) as db:
            return db.execute("SELECT COUNT(*) FROM runs WHERE status='done'").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_sweep_killed_midway_then_restarted_ends_with_every_run_exactly_once(small_dataset_path, tmp_path):
    spec = tmp_path / "tiny.toml"
    spec.write_text(SPEC.format(dataset=small_dataset_path))
    store = tmp_path / "sweep" / "results.sqlite"
    cmd = [sys.executable, "-m", "orad.cli", "sweep", str(spec), "--store", str(store), "--workers", "2"]
    sweep = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 240
    while _done(store) < 1 and time.time() < deadline and sweep.poll() is None:
        time.sleep(0.5)
    assert sweep.poll() is None, "the sweep finished before it could be killed"
    os.killpg(sweep.pid, signal.SIGKILL)  # the sweep and its workers, mid-way
    sweep.wait(timeout=30)
    killed_at = _done(store)
    assert 1 <= killed_at < 4

    done = run_cli("sweep", str(spec), "--store", str(store), "--workers", "2", "--json", timeout=600)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["done"] == 4
    assert "already there" in done.stderr and "sweep: 4/4 done" in done.stderr
    with sqlite3.connect(store) as db:
        runs = db.execute("SELECT key, status, attempts, run_dir FROM runs").fetchall()
        runs_before = db.execute("SELECT wall_clock_s FROM runs").fetchall()
        evals = db.execute("SELECT run_key, attack, eps FROM evals").fetchall()
    assert len(runs) == 4 and all(status == "done" for _, status, _, _ in runs)
    assert sorted(attempts for _, _, attempts, _ in runs)[-1] >= 1
    assert len(evals) == len(set(evals)) == 4 * 2  # clean + random@0.05 for each run, exactly once
    assert {r[0] for r in runs} == {e[0] for e in evals}
    for _, _, _, run_dir in runs:
        assert os.path.isfile(os.path.join(run_dir, "policy.msgpack"))
    with sqlite3.connect(store) as db:  # 400 steps < curve_every: one point, at the end
        curves = [json.loads(c) for (c,) in db.execute("SELECT curve FROM runs")]
    assert all(len(c) == 1 and c[0][0] == 400 for c in curves)

    again = run_cli("sweep", str(spec), "--store", str(store), "--json", timeout=300)
    assert again.returncode == 0 and json.loads(again.stdout)["done"] == 4  # nothing left to do

    # A wider evaluation of the same runs: only the new evaluations are made, no run is trained again.
    spec.write_text(SPEC.format(dataset=small_dataset_path).replace("eps = [0.05]", "eps = [0.05, 0.1]"))
    wider = run_cli("sweep", str(spec), "--store", str(store), "--json", timeout=300)
    assert wider.returncode == 0 and "4 to evaluate again" in wider.stderr, wider.stderr
    with sqlite3.connect(store) as db:
        assert db.execute("SELECT COUNT(*) FROM evals").fetchone()[0] == 4 * 3
        assert db.execute("SELECT COUNT(*) FROM evals WHERE eps=0.05").fetchone()[0] == 4  # kept, not redone
        assert [r[0] for r in db.execute("SELECT wall_clock_s FROM runs")] == [r[0] for r in runs_before]

    # The report, from the store alone: IQM of the stored scores, one row per method.
    report = run_cli("report", str(store), "--out", str(tmp_path / "report"), "--reps", "500")
    assert report.returncode == 0, report.stderr
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert set(summary["lambda"]) == {"TD3+BC", "TD3+BC + actor defense (actor)"}
    with sqlite3.connect(store) as db:
        clean = [v for (v,) in db.execute(
            "SELECT normalized_mean FROM evals JOIN runs ON runs.key = evals.run_key "
            "WHERE attack='clean' AND config LIKE '%\"defense\": \"none\"%'")]
    from scipy import stats as scipy_stats

    iqm = summary["table1"]["methods"]["TD3+BC"]["clean"]["iqm"]["value"]
    assert iqm == pytest.approx(scipy_stats.trim_mean(clean, 0.25))
    table = (tmp_path / "report" / "table1.md").read_text()
    assert "| TD3+BC |" in table and "random@0.05" in table
    assert (tmp_path / "report" / "aggregate.png").stat().st_size > 1000
    assert (tmp_path / "report" / "learning_curves.png").stat().st_size > 1000
    assert "\\begin{tabular}" in (tmp_path / "report" / "table1.tex").read_text()


def test_a_malformed_spec_exits_2_with_a_clear_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[train]\nalgos = ["td3bc"]\n[eval]\n')
    done = run_cli("sweep", str(bad), "--store", str(tmp_path / "s.sqlite"))
    assert done.returncode == 2 and "orad: error:" in done.stderr and "Traceback" not in done.stderr


RAY_SPEC = """
name = "tiny-ray"
[train]
algos = ["td3bc"]
datasets = ["{dataset}"]
defenses = ["none"]
seeds = [0, 1]
steps = 200
[eval]
attacks = ["clean", "random"]
eps = [0.05]
episodes = 1
"""


def _contents(store) -> dict:
    with sqlite3.connect(store) as db:
        return {(label, attack, eps): score for label, attack, eps, score in db.execute(
            "SELECT label, attack, eps, normalized_mean FROM evals JOIN runs ON runs.key = evals.run_key")}


def test_local_and_ray_backends_give_the_same_results(small_dataset_path, tmp_path):
    pytest.importorskip("ray")
    spec = tmp_path / "tiny.toml"
    spec.write_text(RAY_SPEC.format(dataset=small_dataset_path))
    stores = {}
    for backend in ("local", "ray"):
        stores[backend] = tmp_path / backend / "results.sqlite"
        done = run_cli("sweep", str(spec), "--store", str(stores[backend]), "--workers", "2", "--backend", backend,
                       "--json", timeout=600)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)["done"] == 2
    assert "local instance on 127.0.0.1" in done.stderr  # the Ray instance listens on loopback only
    local, ray_results = _contents(stores["local"]), _contents(stores["ray"])
    assert len(local) == 4 and set(local) == set(ray_results)  # the same runs and evaluations
    assert local == ray_results  # and the same numbers, bit for bit
