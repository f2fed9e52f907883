"""The results store on a real SQLite file: concurrent claims, SIGKILLed workers, restarts, bad files."""

from __future__ import annotations

import dataclasses
import json
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from orad.errors import ConfigError
from orad.experiments import spec
from orad.experiments.spec import TrainJob
from orad.experiments.store import Store

SPEC = spec.parse("""
[train]
algos = ["td3bc"]
datasets = ["hopper-medium-replay"]
defenses = ["none", "actor"]
training_attacks = ["default"]
lambdas = [0.1, 1, 10]
seeds = [0, 1, 2, 3, 4]
steps = 100
[eval]
attacks = ["clean"]
episodes = 1
""")

CLAIMER = textwrap.dedent("""
    import sys, time
    from orad.experiments.store import Store
    store = Store(sys.argv[1])
    while (job := store.claim()) is not None:
        print(job.key, flush=True)
        time.sleep(float(sys.argv[2]))
        store.finish(job.key, 1.0, 1.0, "nowhere")
""")


def test_jobs_are_added_once_and_counted(tmp_path):
    store = Store(tmp_path / "results.sqlite")
    assert store.add_jobs("t", list(SPEC.jobs)) == len(SPEC.jobs) == 20
    assert store.add_jobs("t", list(SPEC.jobs)) == 0  # the same spec again: nothing new
    assert store.counts() == {"pending": 20, "running": 0, "done": 0, "failed": 0}
    assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_two_workers_on_one_store_never_take_the_same_job(tmp_path):
    path = tmp_path / "results.sqlite"
    Store(path).add_jobs("t", list(SPEC.jobs))
    workers = [subprocess.Popen([sys.executable, "-c", CLAIMER, str(path), "0.01"], stdout=subprocess.PIPE, text=True)
               for _ in range(2)]
    claimed = [w.communicate(timeout=120)[0].split() for w in workers]
    assert all(w.returncode == 0 for w in workers)
    assert not set(claimed[0]) & set(claimed[1])
    assert sorted(claimed[0] + claimed[1]) == sorted(j.key for j in SPEC.jobs)
    assert Store(path).counts()["done"] == 20


def test_jobs_given_first_are_claimed_before_the_others_and_the_rest_in_added_order(tmp_path):
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("t", list(SPEC.jobs))
    keys = [job.key for job in SPEC.jobs]
    first = frozenset(keys[-2:])
    taken = [store.claim_group(worker="w:1", first=first)[0].key for _ in range(4)]
    assert taken == keys[-2:] + keys[:2]


def test_a_killed_workers_job_is_handed_out_again(tmp_path):
    path = tmp_path / "results.sqlite"
    store = Store(path)
    store.add_jobs("t", list(SPEC.jobs))
    worker = subprocess.Popen([sys.executable, "-c", CLAIMER, str(path), "60"], stdout=subprocess.PIPE, text=True)
    first = worker.stdout.readline().strip()  # it claimed a job and is "training" it
    assert store.claim(worker="other:1", keys=[first]) is None  # a live worker keeps its job
    assert all(r["status"] != "running" or r["key"] == first for r in store.runs())
    worker.send_signal(signal.SIGKILL)
    worker.wait(timeout=30)
    time.sleep(0.1)
    again = store.claim(keys=[first])
    assert again is not None and again.key == first
    row = next(r for r in store.runs() if r["key"] == first)
    assert row["attempts"] == 2 and row["status"] == "running"


def test_a_running_job_of_a_live_worker_is_not_taken(tmp_path):
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("t", list(SPEC.jobs[:1]))
    assert store.claim() is not None  # this process: alive
    assert store.claim() is None


def test_a_remote_workers_job_is_handed_out_again_only_when_its_heartbeat_is_stale(tmp_path):
    import sqlite3

    from orad.experiments.store import STALE_S

    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("t", list(SPEC.jobs[:1]))
    key = store.claim(worker="other-host:123").key
    store.beat(key, worker="other-host:123")
    assert store.claim() is None  # reported just now: alive
    with sqlite3.connect(tmp_path / "results.sqlite") as db:
        db.execute("UPDATE runs SET started=?, heartbeat=?", (time.time() - 2 * STALE_S,) * 2)
    assert store.claim().key == key  # silent for longer than STALE_S: taken for dead


def test_a_claim_from_another_boot_of_a_same_named_host_is_judged_by_its_heartbeat(tmp_path):
    """A store committed on one lent machine and resumed on the next: both are called the same, and the old claim's
    pid may be alive here by chance (here: this very process's pid); the claim must still be handed out again."""
    import os
    import socket
    import sqlite3

    from orad.experiments.store import STALE_S

    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("t", list(SPEC.jobs[:1]))
    key = store.claim().key
    old_claim = f"{socket.gethostname()}:{os.getpid()}"  # as written before boot ids, or by a machine of that name
    with sqlite3.connect(tmp_path / "results.sqlite") as db:
        db.execute("UPDATE runs SET worker=?, started=?, heartbeat=?", (old_claim, *(time.time() - 2 * STALE_S,) * 2))
    assert store.claim().key == key


def test_evaluations_are_recorded_once_per_attack_and_eps(tmp_path):
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("t", list(SPEC.jobs[:1]))
    key = store.claim().key
    store.record_eval(key, "clean", 0.0, 2, 1000.0, [30.0, 32.0], 1.5)
    store.record_eval(key, "clean", 0.0, 2, 1000.0, [30.0, 32.0], 1.5)
    assert store.has_eval(key, "clean", 0.0) and not store.has_eval(key, "critic", 0.05)
    (row,) = store.evals()
    assert row["normalized_mean"] == 31.0
    store.record_eval(key, "critic", 0.05, 2, 900.0, [28.0], 1.5, protocol='{"step_size": 0.01}')
    assert store.has_eval(key, "critic", 0.05, '{"step_size": 0.01}')
    assert not store.has_eval(key, "critic", 0.05, '{"step_size": 0.02}')  # other settings: evaluate again
    store.finish(key, 1.0, 1.0, "nowhere")
    assert store.reopen_incomplete([key], [("clean", 0.0, "")]) == 0  # has every evaluation asked for
    assert store.reopen_incomplete([key], [("clean", 0.0, ""), ("critic", 0.05, '{"step_size": 0.02}')]) == 1
    assert store.counts()["pending"] == 1 and store.claim().key == key


def test_a_file_that_is_not_a_store_is_refused(tmp_path):
    bad = tmp_path / "results.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ConfigError, match="not a usable results store"):
        Store(bad)


def test_a_group_claim_takes_mates_that_differ_only_in_seed_and_lambda(tmp_path):
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs("t", list(SPEC.jobs))
    first = store.claim_group(width=4)
    assert len(first) == 4 and {j.defense for j in first} == {"none"} and len({j.seed for j in first}) == 4
    rest = store.claim_group(width=25)  # the fifth undefended seed: not grouped with the actor-defense runs
    assert [j.defense for j in rest] == ["none"]
    actor = store.claim_group(width=25)
    assert len(actor) == 15 and {(j.lam, j.seed) for j in actor} == {(l, s) for l in (0.1, 1, 10) for s in range(5)}
    assert store.claim_group(width=25) == [] and store.counts()["running"] == 20


def test_a_v0_2_store_reads_back_as_what_it_ran(tmp_path):
    """The quick store as orad 0.2 committed it (tests/data/quick-v0.2.sqlite): the quick preset finds every run by its key (its
    defended grid names the conventions 0.2 used); its actor evaluations of TD3+BC and BCQ still count, its
    CQL actor evaluations (then the squared distance, now the KL) and every robust-critic evaluation (then a
    Q_R with a smoothness term of 0) do not."""
    import shutil

    from orad.experiments.spec import canonical_protocol

    path = tmp_path / "results.sqlite"
    shutil.copy(Path(__file__).resolve().parent / "data" / "quick-v0.2.sqlite", path)  # as 0.2 committed it
    quick = spec.load("quick")
    with sqlite3.connect(path) as db:
        rows = db.execute("SELECT key, config FROM runs").fetchall()
        legacy = {"v0.2" for _, protocol in db.execute("SELECT attack, protocol FROM evals WHERE attack='actor'")
                  if "divergence" not in protocol}
    assert legacy == {"v0.2"}  # this store predates the divergence field (or the test checks nothing)
    assert {j.key for j in quick.jobs} == {key for key, _ in rows}
    by_key = {j.key: j for j in quick.jobs}
    for key, config in rows:  # a row without the convention fields reads back as the preset's job
        assert TrainJob.from_stored(json.loads(config)) == by_key[key]
    store = Store(path)
    stale = {(j.algo, a) for j in quick.jobs for a, e in quick.evaluations
             if not store.has_eval(j.key, a, e, quick.evaluation.protocol(a, j.algo))}
    assert stale == {("td3bc", "robust_critic"), ("cql", "robust_critic"), ("bcq", "robust_critic"),
                     ("cql", "actor")}
    assert canonical_protocol("actor", '{"episodes": 10}') == '{"divergence": "squared_distance", "episodes": 10}'


def test_defense_conventions_change_a_jobs_key_only_when_they_change_its_training():
    base = TrainJob("td3bc", "hopper-expert", "critic", "critic", 1.0, 0, 1000)
    legacy = TrainJob("td3bc", "hopper-expert", "critic", "critic", 1.0, 0, 1000, critic_reduce="sum",
                      clean_target="through", actor_divergence="squared_distance")
    assert base.key != legacy.key  # the authors' conventions are another run than orad 0.2's
    undefended = TrainJob("td3bc", "hopper-expert", "none", "", 0.0, 0, 1000)
    assert undefended.key == dataclasses.replace(undefended, critic_reduce="sum", clean_target="through").key
    assert legacy.conventions == {"critic_reduce": "sum", "clean_target": "through",
                                  "actor_divergence": "squared_distance"} and undefended.conventions == {}
