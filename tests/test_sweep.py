"""Real sweeps: pinned local worker processes, a real local Ray instance and a real two-node Ray cluster on a
real SQLite store; each sweep is SIGKILLed mid-way (with its workers, or a node) and run again; every backend
must end with the same results as the local sweep of `local_store`."""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import psutil  # installed with flax (orbax-checkpoint's dependency)
import pytest

from conftest import run_cli

pytestmark = pytest.mark.slow
RAY = str(Path(sys.executable).parent / "ray")

SPEC = """
name = "tiny"
[train]
algos = ["td3bc"]
datasets = ["{dataset}"]
defenses = ["none", "actor"]
training_attacks = ["default"]
lambdas = [1.0]
seeds = [0, 1]
steps = 200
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


def _contents(store) -> dict:
    with sqlite3.connect(store) as db:
        return {(label, attack, eps): score for label, attack, eps, score in db.execute(
            "SELECT label, attack, eps, normalized_mean FROM evals JOIN runs ON runs.key = evals.run_key")}


def _before_the_widening(store) -> dict:
    """`local_store`'s contents as its sweep made them: without the eps-0.1 scores a test adds later."""
    return {k: v for k, v in _contents(store).items() if k[2] in (0.0, 0.05)}


def _kill_midway_then_finish(spec, store, *options: str) -> subprocess.CompletedProcess:
    """Start the sweep, SIGKILL it with all its workers once a run is done, then run the same command again."""
    cmd = [sys.executable, "-m", "orad.cli", "sweep", str(spec), "--store", str(store), "--workers", "2", *options]
    sweep = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 240
    while _done(store) < 1 and time.time() < deadline and sweep.poll() is None:
        time.sleep(0.5)
    assert sweep.poll() is None, "the sweep finished before it could be killed"
    os.killpg(sweep.pid, signal.SIGKILL)  # the sweep and its workers (and a local Ray instance), mid-way
    sweep.wait(timeout=30)
    assert 1 <= _done(store) < 4
    done = run_cli("sweep", str(spec), "--store", str(store), "--workers", "2", "--json", *options, timeout=600)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["done"] == 4
    assert "already there" in done.stderr and "sweep: 4/4 done" in done.stderr
    with sqlite3.connect(store) as db:
        runs = db.execute("SELECT key, status, run_dir, curve FROM runs").fetchall()
        evals = db.execute("SELECT run_key, attack, eps FROM evals").fetchall()
        machines = {m for (m,) in db.execute("SELECT machine FROM runs")}
    from orad import machine

    # where each run trained, for the training-cost table: each worker pinned to one core
    assert machines == {f"{machine.cpu()}, 1 of {os.cpu_count()} cores"}
    assert len(runs) == 4 and all(status == "done" for _, status, _, _ in runs)
    assert len(evals) == len(set(evals)) == 4 * 2  # clean + random@0.05 for each run, exactly once
    assert {r[0] for r in runs} == {e[0] for e in evals}
    for _, _, run_dir, curve in runs:
        assert os.path.isfile(os.path.join(run_dir, "policy.msgpack"))
        assert [p[0] for p in json.loads(curve)] == [200]  # 200 steps < curve_every: one point, at the end
    return done


@pytest.fixture(scope="module")
def local_store(small_dataset_path, tmp_path_factory):
    root = tmp_path_factory.mktemp("local")
    spec = root / "tiny.toml"
    spec.write_text(SPEC.format(dataset=small_dataset_path))
    store = root / "sweep" / "results.sqlite"
    _kill_midway_then_finish(spec, store)
    return spec, store


def test_a_local_sweep_killed_midway_then_restarted_ends_with_every_run_exactly_once(local_store, small_dataset_path,
                                                                                     tmp_path):
    spec, store = local_store
    before = _contents(store)
    again = run_cli("sweep", str(spec), "--store", str(store), "--json", timeout=300)
    assert again.returncode == 0 and json.loads(again.stdout)["done"] == 4  # nothing left to do

    # A wider evaluation of the same runs: only the new evaluations are made, no run is trained again.
    wider_spec = tmp_path / "wider.toml"
    wider_spec.write_text(SPEC.format(dataset=small_dataset_path).replace("eps = [0.05]", "eps = [0.05, 0.1]"))
    with sqlite3.connect(store) as db:
        trained = db.execute("SELECT key, wall_clock_s FROM runs").fetchall()
    wider = run_cli("sweep", str(wider_spec), "--store", str(store), "--json", timeout=300)
    assert wider.returncode == 0 and "4 to evaluate again" in wider.stderr, wider.stderr
    with sqlite3.connect(store) as db:
        assert db.execute("SELECT COUNT(*) FROM evals").fetchone()[0] == 4 * 3
        assert db.execute("SELECT key, wall_clock_s FROM runs").fetchall() == trained
    after = _contents(store)
    assert {k: v for k, v in after.items() if k in before} == before  # kept, not redone

    # The report, from the store alone: IQM of the stored scores, one row per method.
    report = run_cli("report", str(store), "--out", str(tmp_path / "report"), "--reps", "500")
    assert report.returncode == 0, report.stderr
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert set(summary["lambda"]) == {"TD3+BC", "TD3+BC + actor defense (actor)"}
    clean = [v for (label, attack, _), v in after.items() if attack == "clean" and label.startswith("td3bc/")]
    from scipy import stats as scipy_stats

    iqm = summary["table1"]["methods"]["TD3+BC"]["clean"]["iqm"]["value"]
    assert len(clean) == 2 and iqm == pytest.approx(scipy_stats.trim_mean(clean, 0.25))
    table = (tmp_path / "report" / "table1.md").read_text()
    assert "| TD3+BC |" in table and "random@0.05" in table
    for figure in ("aggregate.png", "learning_curves.png", "robustness.png"):
        assert (tmp_path / "report" / figure).stat().st_size > 1000
    assert "\\begin{tabular}" in (tmp_path / "report" / "table1.tex").read_text()


def test_status_shows_where_each_running_job_stands_from_its_run_directory(local_store, tmp_path):
    """`orad sweep --status` on a store whose sweep is running: each running job's phase, read from its run
    directory (training step, the Q_R fit's chunk, or evaluations stored), without writing anything."""
    import shutil

    import numpy as np

    from orad import checkpoint
    from orad.experiments.runner import run_progress
    from orad.experiments.store import this_worker
    from orad.rundir import RunDir

    _, store = local_store
    copy = tmp_path / "sweep" / "results.sqlite"
    shutil.copytree(store.parent, copy.parent)
    with sqlite3.connect(copy) as db:
        key = db.execute("SELECT key FROM runs ORDER BY key LIMIT 1").fetchone()[0]
        db.execute("UPDATE runs SET status='running', worker='elsewhere:1', heartbeat=? WHERE key=?", (time.time(), key))
        stored = db.execute("SELECT COUNT(*) FROM evals WHERE run_key=?", (key,)).fetchone()[0]
    status = run_cli("sweep", "--status", "--store", str(copy), "--json")
    assert status.returncode == 0, status.stderr
    (running,) = json.loads(status.stdout)["running_runs"]
    assert running["worker"] == "elsewhere:1" and running["progress"] == f"evaluating: {stored} evaluations stored"
    text = run_cli("sweep", "--status", "--store", str(copy))
    assert f"running: {running['label']} (elsewhere:1): evaluating: {stored} evaluations stored" in text.stdout
    assert json.loads(status.stdout)["running_worker_gone"] == 0 and "worker gone" not in text.stdout
    with sqlite3.connect(copy) as db:  # that worker falls silent: its run is counted as one to hand out again
        db.execute("UPDATE runs SET heartbeat=?, started=? WHERE key=?", (time.time() - 3600, time.time() - 3600, key))
    text = run_cli("sweep", "--status", "--store", str(copy))
    assert "1 running (1 of them with their worker gone, to be handed out again)" in text.stdout, text.stdout
    assert "its worker is gone: the sweep hands the run out again" in text.stdout
    with sqlite3.connect(copy) as db:
        db.execute("UPDATE runs SET heartbeat=? WHERE key=?", (time.time(), key))

    folder = copy.parent / "runs" / key
    with sqlite3.connect(copy) as db:
        db.row_factory = sqlite3.Row
        run = dict(db.execute("SELECT * FROM runs WHERE key=?", (key,)).fetchone())
    partial = folder / "robust_critic" / "qr_test_seed0.partial.msgpack"
    partial.parent.mkdir(exist_ok=True)
    checkpoint.save(partial, {"w": np.zeros(2, np.float32)}, {"done": 3, "chunks": 10})
    assert run_progress(copy, run, stored) == "robust critic's Q_R fit: chunk 3 of 10 done"
    partial.write_bytes(b"cut short")  # caught while being written
    assert run_progress(copy, run, stored) == "robust critic's Q_R fit: in progress"
    partial.unlink()  # a fit started, its first chunk not saved yet
    assert run_progress(copy, run, stored) == (f"robust critic's Q_R fit: examining the policy, then chunk 1 "
                                               f"({stored} evaluations stored)")
    (partial.parent / "qr_test_seed0.json").write_text("{}")  # a finished fit: the evaluations go on
    assert run_progress(copy, run, stored) == f"evaluating: {stored} evaluations stored"
    shutil.rmtree(partial.parent)
    last = [r for r in RunDir.at(folder).read_metrics() if "steps_per_s" in r][-1]
    RunDir.at(folder).result_file.unlink()  # as while it trains
    assert run_progress(copy, run, 0) == f"training: step {last['step']} of 200 ({last['steps_per_s']:.0f} updates/s)"
    shutil.rmtree(folder)
    now = time.time()
    assert run_progress(copy, {**run, "heartbeat": now}, 0) == "its run directory is on its worker's machine"
    assert run_progress(copy, {**run, "started": now - 3600, "heartbeat": now - 3600},
                        0) == "its worker is gone: the sweep hands the run out again"
    here = {**run, "worker": this_worker(), "started": now - 3600, "heartbeat": now - 3600}
    assert run_progress(copy, here, 0) == "preparing: no run directory yet (its dataset is being built or loaded)"


def test_another_q_r_fit_in_the_spec_evaluates_only_the_robust_critic_attack_again(local_store, small_dataset_path,
                                                                                      tmp_path):
    import shutil

    _, store = local_store
    shutil.copytree(store.parent, tmp_path / "sweep")  # the store with its run directories, left as it was
    store = tmp_path / "sweep" / "results.sqlite"
    one_run = SPEC.format(dataset=small_dataset_path).replace('["none", "actor"]', '["none"]').replace(
        "seeds = [0, 1]", "seeds = [0]").replace('"random"]', '"random", "robust_critic"]')

    def sweep(fit_steps):
        spec = tmp_path / f"fit{fit_steps}.toml"
        spec.write_text(one_run + f"[eval.robust_critic]\ntransitions = 300\nepisodes = 2\nfit_steps = {fit_steps}\n")
        done = run_cli("sweep", str(spec), "--store", str(store), "--workers", "1", "--json", timeout=300)
        assert done.returncode == 0 and "1 to evaluate again" in done.stderr, done.stderr
        with sqlite3.connect(store) as db:
            return {attack: (protocol, wall) for attack, protocol, wall in db.execute(
                "SELECT attack, protocol, evals.wall_clock_s FROM evals JOIN runs ON runs.key = evals.run_key "
                "WHERE runs.label LIKE 'td3bc/%/seed0'")}

    first = sweep(50)
    assert json.loads(first["robust_critic"][0])["q_r_fit"] == "50 TD steps on 300 transitions, episodes 2"
    second = sweep(60)  # another fit: the robust critic attack again, with a Q_R of its own
    assert json.loads(second["robust_critic"][0])["q_r_fit"] == "60 TD steps on 300 transitions, episodes 2"
    assert {a: v for a, v in second.items() if a != "robust_critic"} == {
        a: v for a, v in first.items() if a != "robust_critic"}  # clean and random: kept, not redone
    (run_dir,) = [p for p in (tmp_path / "sweep" / "runs").iterdir() if (p / "robust_critic").is_dir()]
    fits = sorted(json.loads(f.read_text())["config"]["fit_steps"] for f in (run_dir / "robust_critic").glob("*.json"))
    assert fits == [50, 60] and not list((run_dir / "robust_critic").glob("*.partial.msgpack"))

    # `--status` tells reopened runs (trained, only evaluations left) from runs still to train
    from orad.experiments.store import Store

    with sqlite3.connect(store) as db:
        keys = [k for (k,) in db.execute("SELECT key FROM runs")]
    assert Store(store).reopen_incomplete(keys, [("robust_critic", 0.05, '{"q_r": "another fit"}')]) == len(keys)
    status = run_cli("sweep", "--status", "--store", str(store), "--json")
    assert json.loads(status.stdout)["to_evaluate_again"] == len(keys) == json.loads(status.stdout)["pending"]


def test_scores_of_another_policy_are_made_again_never_mixed_with_this_ones(local_store, tmp_path):
    """A run trained again (on a new machine its run directory is gone, and it trains on that machine's build of
    the data) must not keep the scores of its first policy: each stored evaluation names the evaluated policy's
    digest, and before evaluating a run the sweep drops those of another policy, or of none (stores written
    before digests), and makes them again."""
    import shutil

    from orad.policy import load_policy

    spec, store = local_store
    shutil.copytree(store.parent, tmp_path / "sweep")  # the store with its run directories, left as it was
    store = tmp_path / "sweep" / "results.sqlite"
    query = "SELECT run_key, attack, eps, policy, normalized_mean, wall_clock_s FROM evals"
    with sqlite3.connect(store) as db:
        before = {(k, a, e): (p, score, wall) for k, a, e, p, score, wall in db.execute(query)}
        keys = sorted(k for (k,) in db.execute("SELECT key FROM runs"))
    digest = {k: load_policy(tmp_path / "sweep" / "runs" / k).digest for k in keys}
    assert len(set(digest.values())) == 4 and all(p == digest[k] for (k, _, _), (p, _, _) in before.items())

    first, second = keys[:2]
    with sqlite3.connect(store) as db:  # as if made of an earlier training's policy, and before digests
        db.execute("UPDATE evals SET policy='0123456789abcdef', normalized_mean=-1 WHERE run_key=? AND "
                   "attack='clean'", (first,))
        db.execute("UPDATE evals SET policy='', normalized_mean=-1 WHERE run_key=? AND attack='random' AND eps=0.05",
                   (second,))
        db.execute("UPDATE runs SET status='pending' WHERE key IN (?, ?)", (first, second))
    done = run_cli("sweep", str(spec), "--store", str(store), "--workers", "2", "--json", timeout=300)
    assert done.returncode == 0 and json.loads(done.stdout)["done"] == 4, done.stderr
    with sqlite3.connect(store) as db:
        after = {(k, a, e): (p, score, wall) for k, a, e, p, score, wall in db.execute(query)}
    assert after.keys() == before.keys() and all(p == digest[k] for (k, _, _), (p, _, _) in after.items())
    redone = {(first, "clean", 0.0), (second, "random", 0.05)}
    for cell in redone:  # made again of the run's own policy: its score again, a new timing
        assert after[cell][1] == before[cell][1] and after[cell][2] != before[cell][2]
    assert {c: v for c, v in after.items() if c not in redone} == {c: v for c, v in before.items() if c not in redone}


def test_a_run_carried_to_another_machine_after_its_training_goes_on_with_its_policy_on_that_machines_data(
        small_dataset_path, tmp_path):
    """What benchmarks/paper_cpu.sh does between sessions: `carry pack` copies each run in flight whose training
    is done (never one still training, never a checkpoint); on the next machine, whose build of the named
    dataset has other bytes (another CPU type's last bits: here one reward changed), `carry unpack` puts it back
    and the sweep evaluates that policy without training it again: its stored evaluations kept, the others made
    of the same policy (the same scores), its record naming the data it trained on."""
    import shutil

    import h5py

    from orad.experiments import carry
    from orad.policy import load_policy

    def home_with(name: str, reward_shift: float) -> dict:  # a cache holding a build of hopper-medium
        datasets = tmp_path / name / "datasets"
        datasets.mkdir(parents=True)
        shutil.copy(small_dataset_path, datasets / "hopper-medium.hdf5")
        with h5py.File(datasets / "hopper-medium.hdf5", "r+") as f:
            f["rewards"][0] += reward_shift
        return {"ORAD_HOME": str(tmp_path / name)}

    spec = tmp_path / "named.toml"
    spec.write_text(SPEC.format(dataset="hopper-medium").replace('["none", "actor"]', '["none"]').replace(
        '"random"]', '"random", "robust_critic"]') + "[eval.robust_critic]\ntransitions = 300\nepisodes = 2\n"
        "fit_steps = 50\n")
    before, after = tmp_path / "before" / "results.sqlite", tmp_path / "after" / "results.sqlite"
    done = run_cli("sweep", str(spec), "--store", str(before), "--workers", "1", env=home_with("home1", 0.0))
    assert done.returncode == 0, done.stderr
    query = ("SELECT label, attack, eps, normalized_mean, evals.wall_clock_s, policy FROM evals "
             "JOIN runs ON runs.key = evals.run_key")
    with sqlite3.connect(before) as db:
        first = {(label, a, e): (score, wall, p) for label, a, e, score, wall, p in db.execute(query)}
        keys = dict(db.execute("SELECT label, key FROM runs"))
        trained, cut = keys["td3bc/hopper-medium/seed0"], keys["td3bc/hopper-medium/seed1"]
        # the machine stops: seed 0 in its evaluations (two made), seed 1 still training (no result yet)
        db.execute("UPDATE runs SET status='running', worker='vm@gone:1', heartbeat=0, started=0 WHERE key IN (?, ?)",
                   (trained, cut))
        db.execute("DELETE FROM evals WHERE run_key=? AND attack IN ('random', 'robust_critic')", (trained,))
        db.execute("DELETE FROM evals WHERE run_key=?", (cut,))
    runs = before.parent / "runs"
    shutil.rmtree(runs / trained / "robust_critic")
    (runs / cut / "result.json").unlink()
    policy_bytes, metrics = (runs / trained / "policy.msgpack").read_bytes(), (runs / trained / "metrics.jsonl").read_text()

    folder = tmp_path / "in_flight"
    assert [label for label, _ in carry.pack(before, runs, folder)] == ["td3bc/hopper-medium/seed0"]
    assert sorted(p.name for p in (folder / trained).iterdir()) == sorted(carry.KEPT)  # no checkpoint, no data
    after.parent.mkdir()
    source, copy = sqlite3.connect(before), sqlite3.connect(after)  # a consistent copy, as `publish` makes
    source.backup(copy)
    source.close(), copy.close()
    assert carry.unpack(folder, after.parent / "runs") == [after.parent / "runs" / trained]
    assert carry.unpack(folder, after.parent / "runs") == []  # a run directory already there is left alone
    done = run_cli("sweep", str(spec), "--store", str(after), "--workers", "1", "--json", env=home_with("home2", 1.0))
    assert done.returncode == 0 and json.loads(done.stdout)["done"] == 2, done.stderr

    moved = after.parent / "runs" / trained
    assert (moved / "policy.msgpack").read_bytes() == policy_bytes and (moved / "metrics.jsonl").read_text() == metrics
    assert not (moved / "checkpoint.msgpack").exists()  # not trained again
    with sqlite3.connect(after) as db:
        second = {(label, a, e): (score, wall, p) for label, a, e, score, wall, p in db.execute(query)}
        data = {key: json.loads(d)["sha256"] for key, d in db.execute("SELECT key, data FROM runs")}
    ours = {c: v for c, v in second.items() if c[0].endswith("seed0")}
    assert ours.keys() == {c for c in first if c[0].endswith("seed0")}
    assert {v[2] for v in ours.values()} == {load_policy(moved).digest}
    clean = ("td3bc/hopper-medium/seed0", "clean", 0.0)
    assert ours[clean] == first[clean]  # kept as it was stored
    assert all(ours[c][0] == first[c][0] for c in ours)  # the others made again, of the same policy
    assert data[trained] == json.loads((moved / "run.json").read_text())["identity"]["dataset"]["sha256"]
    assert data[cut] != data[trained]  # the run that was still training trained again, on this machine's data


def test_a_ray_sweep_killed_midway_then_restarted_gives_the_local_results_bit_for_bit(local_store, tmp_path):
    pytest.importorskip("ray")
    spec, local = local_store
    store = tmp_path / "ray" / "results.sqlite"
    done = _kill_midway_then_finish(spec, store, "--backend", "ray")
    assert "local instance on 127.0.0.1" in done.stderr  # the Ray instance listens on loopback only
    ray_results = _contents(store)
    assert len(ray_results) == 8 and ray_results == _before_the_widening(local)  # the same numbers, bit for bit


def test_a_vmapped_sweep_trains_seed_and_lambda_mates_as_one_program_with_the_separate_runs_numbers(
        local_store, tmp_path):
    import jax
    import numpy as np

    import orad

    spec, local = local_store
    store = tmp_path / "vmapped" / "results.sqlite"
    done = run_cli("sweep", str(spec), "--store", str(store), "--workers", "1", "--vmap", "4", "--json",
                   "--log", "csv,wandb", timeout=600, env={"WANDB_MODE": "offline", "WANDB_SILENT": "true"})
    assert done.returncode == 0 and json.loads(done.stdout)["done"] == 4, done.stderr
    with sqlite3.connect(store) as db:
        runs = dict(db.execute("SELECT label, run_dir FROM runs").fetchall())
        assert db.execute("SELECT COUNT(*) FROM evals").fetchone()[0] == 4 * 2
    with sqlite3.connect(local) as db:
        separate = dict(db.execute("SELECT label, run_dir FROM runs").fetchall())
    assert runs.keys() == separate.keys()
    for label, run_dir in runs.items():
        a, b = orad.load_policy(run_dir), orad.load_policy(separate[label])
        for x, y in zip(jax.tree.leaves(a.actor_params), jax.tree.leaves(b.actor_params)):
            # float rounding of the wider program drifts through training: measured on zoo v2's hopper-medium,
            # 13 of 65536 actor weights off by up to 5.2e-5 (a wrong seed or lambda gives ~1e-2)
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-4, err_msg=label)
    assert not any((store.parent / "runs" / "vmapped").iterdir())  # group checkpoints removed once split

    # --log: each member's records went to its own run directory's trackers; W&B groups them under the spec.
    from test_workflow import _csv, _expected, _wandb_runs

    for label, run_dir in runs.items():
        run = Path(run_dir)
        (folder,) = (run / "csv").iterdir()
        seed = int(folder.name.split("_")[1])
        shown, expected = _csv(folder), _expected(run, seed)
        assert set(expected) <= set(shown), label
        for tag, points in expected.items():
            assert [s for s, _ in shown[tag]] == [s for s, _ in points], (label, tag)
            np.testing.assert_allclose([v for _, v in shown[tag]], [v for _, v in points], rtol=1e-6)
        assert [s for s, _ in shown["eval/clean/normalized"]] == [200] and "eval/random@0.05/return" in shown
        (wandb_run,) = _wandb_runs(run).values()
        assert wandb_run["group"] == "tiny"


def test_a_malformed_spec_exits_2_with_a_clear_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[train]\nalgos = ["td3bc"]\n[eval]\n')
    done = run_cli("sweep", str(bad), "--store", str(tmp_path / "s.sqlite"))
    assert done.returncode == 2 and "orad: error:" in done.stderr and "Traceback" not in done.stderr


def test_a_first_pattern_that_matches_no_run_is_refused_before_the_store_is_made(tmp_path):
    done = run_cli("sweep", "smoke", "--first", "td3bc*/walker2d-*", "--store", str(tmp_path / "s.sqlite"))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert "--first 'td3bc*/walker2d-*' matches no run of spec smoke" in done.stderr
    assert not (tmp_path / "s.sqlite").exists()


def test_a_q_r_budget_the_episodes_cannot_hold_is_refused_before_anything_trains(tmp_path):
    """The authors' 100k examination transitions with orad's 10 examination episodes of at most 1000 steps:
    refused when the sweep starts (not after every run's training), and the store is left without jobs."""
    spec = tmp_path / "budget.toml"
    spec.write_text(SPEC.format(dataset="hopper-medium-replay").replace('"random"]', '"random", "robust_critic"]')
                    + "[eval.robust_critic]\ntransitions = 100000\n")
    done = run_cli("sweep", str(spec), "--store", str(tmp_path / "s.sqlite"))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert "[eval.robust_critic] on hopper-medium-replay: robust critic: a buffer of 100000 transitions" in done.stderr
    assert "raise episodes (--rc-episodes)" in done.stderr and not (tmp_path / "s.sqlite").exists()


# A real two-node Ray cluster, compared with `local_store` (one sweep fewer than a file of its own).

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _raylets() -> dict[int, psutil.Process]:
    """node-manager port -> raylet process, for the raylets on this machine."""
    found = {}
    for proc in psutil.process_iter(["name", "cmdline"]):
        cmdline = proc.info["cmdline"] or []
        if cmdline and os.path.basename(cmdline[0]) == "raylet":
            port = next((int(a.split("=", 1)[1]) for a in cmdline if a.startswith("--node_manager_port=")), None)
            found[port] = proc
    return found


@pytest.fixture
def cluster(tmp_path, monkeypatch):
    """A head (GCS on a free loopback port) and a second node joined with `ray start --address`, stopped and
    cleaned up afterwards. Yields (address, the second node's raylet process)."""
    pytest.importorskip("ray")
    import secrets
    import shutil
    import tempfile

    # Ray >= 2.61 starts a cluster only with an auth token; this cluster's own, in the environment every node
    # and driver started here inherits (never the user's ~/.ray/auth_token, which a fresh machine lacks)
    monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    temp = tempfile.mkdtemp(prefix="oradray", dir="/tmp")  # short: Ray's socket paths must fit in 107 bytes
    port, second_manager = _free_port(), _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    common = ["--num-cpus", "1", "--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
    head = subprocess.run([RAY, "start", "--head", "--port", str(port), "--include-dashboard", "false",
                           "--temp-dir", temp, "--resources", '{"head_node": 1}', *common],
                          capture_output=True, text=True, env=env, timeout=180)
    assert head.returncode == 0, head.stderr
    try:
        before = set(_raylets())
        second = subprocess.run([RAY, "start", "--address", f"127.0.0.1:{port}", "--node-manager-port",
                                 str(second_manager), "--resources", '{"second_node": 1}', *common],
                                capture_output=True, text=True, env=env, timeout=180)
        assert second.returncode == 0, second.stderr
        raylet = _raylets()[second_manager]
        assert second_manager not in before
        yield f"127.0.0.1:{port}", raylet
    finally:  # this cluster's processes only (`ray stop` would also stop a user's own cluster on this machine)
        ours = [p for p in psutil.process_iter(["cmdline"]) if temp in " ".join(p.info["cmdline"] or [])]
        for proc in ours:
            _kill_tree(proc)
        psutil.wait_procs(ours, timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


def _running(store) -> list[str]:
    try:
        with sqlite3.connect(store, timeout=5) as db:
            return [r[0] for r in db.execute("SELECT worker FROM runs WHERE status='running'")]
    except sqlite3.Error:
        return []


def _kill_tree(proc: psutil.Process) -> None:
    family = [proc, *proc.children(recursive=True)]
    for p in family:
        try:
            p.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass


def _sweep(spec, store, address):
    cmd = [sys.executable, "-m", "orad.cli", "sweep", str(spec), "--store", str(store), "--workers", "2",
           "--backend", "ray", "--address", address]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for(condition, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_sweep_on_a_two_node_ray_cluster_survives_losing_a_node_and_its_drivers_death(cluster, local_store,
                                                                                         tmp_path):
    """A real two-node Ray cluster on this machine (a head and a second `ray start --address` node on loopback,
    each with one CPU), a sweep across both; the second node is SIGKILLed (its raylet and its workers) while it
    holds a running job, and the sweep ends on the head with every run and evaluation exactly once, equal bit
    for bit to the single-machine store. Then the head's driver is killed and started again against the same
    cluster."""
    address, second_raylet = cluster
    spec, local_store_path = local_store
    local = _before_the_widening(local_store_path)  # the single-machine reference

    # Across both nodes; the second node dies while it runs a job.
    store = tmp_path / "cluster" / "results.sqlite"
    sweep = _sweep(spec, store, address)
    on_second = {p.pid for p in second_raylet.children(recursive=True)}

    def second_node_busy():
        pids = {int(w.rsplit(":", 1)[1]) for w in _running(store)}
        on_second.update(p.pid for p in second_raylet.children(recursive=True))
        return len(pids) == 2 and pids & on_second

    _wait_for(second_node_busy, 300, "a job running on each node")
    _kill_tree(second_raylet)
    out, err = sweep.communicate(timeout=900)
    assert sweep.returncode == 0, err
    assert "sweep: 4/4 done" in err
    with sqlite3.connect(store) as db:
        runs = db.execute("SELECT status, attempts FROM runs").fetchall()
        evals = db.execute("SELECT run_key, attack, eps FROM evals").fetchall()
    assert all(status == "done" for status, _ in runs) and len(runs) == 4
    assert max(attempts for _, attempts in runs) == 2  # the job of the dead node, handed out again
    assert len(evals) == len(set(evals)) == 4 * 2
    assert _contents(store) == local  # the same numbers, bit for bit

    # The driver killed mid-way (its tasks die with it), then started again against the same cluster.
    again = tmp_path / "driver" / "results.sqlite"
    sweep = _sweep(spec, again, address)
    _wait_for(lambda: _running(again), 300, "a running job")
    os.killpg(sweep.pid, signal.SIGKILL)
    sweep.wait(timeout=60)
    done = run_cli("sweep", str(spec), "--store", str(again), "--workers", "1", "--backend", "ray", "--address",
                   address, "--json", timeout=900)
    assert done.returncode == 0 and json.loads(done.stdout)["done"] == 4, done.stderr
    assert _contents(again) == local
