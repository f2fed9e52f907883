"""Faults of the storage under a run: a disk that fills up (checkpoints, dataset builds, policy saves, attack
reports, store transactions), bytes that rot (checksums on every checkpoint, policy and Q_R cache, and the
previous checkpoint kept), and readers of a store that a sweep is writing."""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import run_cli, short_run_command

pytestmark = pytest.mark.slow


class SmallDisk:
    """A folder whose file system runs out of space: a tmpfs where this machine allows mounting (root), else an
    ordinary folder whose writers run under a per-process file-size limit (RLIMIT_FSIZE, with SIGXFSZ ignored
    so a write past it fails with EFBIG instead of killing the process). `fill(leave)` leaves `leave` bytes
    (tmpfs: free space; otherwise: the largest file a writer may write); `free()` gives the room back."""

    def __init__(self, root: Path, size: int = 64 << 20):
        self.root, self.limit, self.filler = root, None, root / "filler"
        root.mkdir(parents=True, exist_ok=True)
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(root)],
                                 capture_output=True)
        self.tmpfs = mounted.returncode == 0

    def fill(self, leave: int) -> None:
        if not self.tmpfs:
            self.limit = leave
            return
        stats = os.statvfs(self.root)
        free = stats.f_bavail * stats.f_frsize
        with open(self.filler, "ab") as f:
            f.write(b"\0" * max(0, free - leave))

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)
        self.limit = None

    def run(self, *args: str, **kwargs) -> subprocess.CompletedProcess:
        if self.limit is None:
            return run_cli(*args, **kwargs)
        limit = self.limit

        def limited():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        return run_cli(*args, preexec_fn=limited, **kwargs)

    def close(self) -> None:
        if self.tmpfs:  # lazily: a file a failed test left open must not keep the mount
            subprocess.run(["umount", "-l", str(self.root)], capture_output=True)


@pytest.fixture
def disk(tmp_path):
    small = SmallDisk(tmp_path / "disk")
    yield small
    small.close()


def _no_space(result: subprocess.CompletedProcess, path: Path) -> None:
    assert result.returncode == 2, result.stderr
    assert f"orad: error: {path}: no space left to write it" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def _remove_temporaries(run: Path) -> None:
    """The killed writer's temporary file (orad removes it at its next write of that file, which would free its
    room): removed first, so the disk is as full as the test makes it."""
    for orphan in run.glob(".*.tmp-*"):
        orphan.unlink()


def _train(dataset, out, *extra):
    return ("train", "--dataset", str(dataset), "--steps", "400", "--seeds", "0,1", "--log-every", "100",
            "--checkpoint-every", "200", "--out", str(out), "--no-progress", *extra)


# ---- a disk that fills up -----------------------------------------------------------------------------------

def test_a_full_disk_stops_training_at_a_checkpoint_and_the_same_command_finishes_once_there_is_room(
        disk, small_dataset_path, tmp_path):
    from orad import checkpoint

    run = disk.root / "run"
    # Killed before the rename of its 2nd checkpoint (run.json, config.toml, checkpoint@200, checkpoint@400):
    # the run holds its checkpoint at step 200 (moved aside as the previous one).
    killed = disk.run(*_train(small_dataset_path, run), env={"ORAD_KILL_AT": "fileio.before_rename:4"})
    assert killed.returncode == -9, killed.stderr
    _remove_temporaries(run)
    size = (run / "checkpoint.prev.msgpack").stat().st_size
    disk.fill(size // 2)  # less room than one checkpoint
    full = disk.run(*_train(small_dataset_path, run))
    _no_space(full, run / "checkpoint.msgpack")
    kept = [f for f in (run / "checkpoint.msgpack", run / "checkpoint.prev.msgpack") if f.is_file()]
    assert [checkpoint.read_meta(f)["step"] for f in kept] == [200]  # the last good checkpoint, whole
    assert not list(run.glob(".*.tmp-*")) and not (run / "policy.msgpack").exists()

    disk.free()
    done = run_cli(*_train(small_dataset_path, run))
    assert done.returncode == 0 and "from step 200/400" in done.stderr, done.stderr
    reference = tmp_path / "reference"
    assert run_cli(*_train(small_dataset_path, reference)).returncode == 0
    import orad

    for x, y in zip(jax.tree.leaves(orad.load_policy(run).actor_params),
                    jax.tree.leaves(orad.load_policy(reference).actor_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # as if nothing had happened


def test_a_full_disk_stops_the_policy_save_with_the_final_checkpoint_kept(disk, small_dataset_path):
    run = disk.root / "run"
    # Killed before the policy's rename (run.json, config.toml, checkpoint@200, checkpoint@400, policy): the
    # run holds its final checkpoint and no policy.
    killed = disk.run(*_train(small_dataset_path, run), env={"ORAD_KILL_AT": "fileio.before_rename:5"})
    assert killed.returncode == -9 and not (run / "policy.msgpack").exists(), killed.stderr
    _remove_temporaries(run)
    disk.fill(4096)
    _no_space(disk.run(*_train(small_dataset_path, run)), run / "policy.msgpack")
    disk.free()
    done = run_cli(*_train(small_dataset_path, run), "--json")
    assert done.returncode == 0 and json.loads(done.stdout)["steps"] == 400, done.stderr
    assert "from step 400/400" in done.stderr and (run / "policy.msgpack").is_file()


def test_a_full_disk_stops_a_dataset_build_leaving_no_file_and_the_rebuild_is_the_same(disk, tmp_path):
    target = disk.root / "small.hdf5"
    command = ("data", "build", "hopper-medium", "--transitions", "5000", "--out", str(target), "--no-progress")
    disk.fill(64 << 10)
    _no_space(disk.run(*command), target)
    assert not target.exists() and not list(disk.root.glob(".small.hdf5.tmp-*"))
    disk.free()
    assert run_cli(*command).returncode == 0
    reference = tmp_path / "reference.hdf5"
    assert run_cli("data", "build", "hopper-medium", "--transitions", "5000", "--out", str(reference),
                   "--no-progress").returncode == 0
    assert target.read_bytes() == reference.read_bytes()


def test_a_full_disk_stops_an_attack_report_with_the_previous_report_intact(disk, trained_run):
    run = disk.root / "run"
    shutil.copytree(trained_run, run, ignore=shutil.ignore_patterns("attacks", "robust_critic", "tensorboard", "csv"))
    command = ("attack", str(run), "--attacks", "clean,random", "--eps", "0.05", "--episodes", "1", "--json",
               "--quiet")
    first = run_cli(*command)
    assert first.returncode == 0, first.stderr
    (report,) = (run / "attacks").glob("*.json")
    before = report.read_bytes()
    disk.fill(1024)
    _no_space(disk.run(*command), report)
    assert report.read_bytes() == before
    disk.free()
    again = run_cli(*command)
    assert again.returncode == 0 and json.loads(again.stdout)["results"] == json.loads(before)["results"]


STORE_WRITER = """
import sys
from orad.experiments.store import Store
store = Store(sys.argv[1])
for i in range(int(sys.argv[2]), int(sys.argv[3])):
    store.record_eval(f"run{i}", "clean", 0.0, 10, 1.0, [float(i)] * 100, 1.0, "p" * 200)
print("wrote", sys.argv[3])
"""


def test_a_full_disk_stops_a_store_transaction_with_every_committed_row_intact(disk):
    store = disk.root / "results.sqlite"
    writer = [sys.executable, "-c", STORE_WRITER, str(store)]
    assert subprocess.run([*writer, "0", "20"], capture_output=True).returncode == 0
    disk.fill(256 << 10)  # room to open it and write some more rows, not all
    if disk.tmpfs:
        full = subprocess.run([*writer, "20", "100000"], capture_output=True, text=True)
    else:  # the limit applies to the writer only
        limit = disk.limit
        full = subprocess.run([*writer, "20", "100000"], capture_output=True, text=True, preexec_fn=lambda: (
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN), resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))))
    assert full.returncode == 1 and f"DiskFullError: {store}: no space left to write it" in full.stderr, full.stderr
    spec = disk.root.parent / "tiny.toml"  # the command line on the same full disk: adding a sweep's jobs
    from test_sweep import SPEC

    spec.write_text(SPEC.format(dataset="hopper-medium"))
    _no_space(disk.run("sweep", str(spec), "--store", str(store)), store)
    disk.free()  # (SQLite needs room for its -shm file even to read)
    with sqlite3.connect(store) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        rows = [r[0] for r in db.execute("SELECT run_key FROM evals ORDER BY rowid")]
    assert 20 < len(rows) < 100000 and rows == [f"run{i}" for i in range(len(rows))]  # every committed row
    again = subprocess.run([*writer, str(len(rows)), str(len(rows) + 50)], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    with sqlite3.connect(store) as db:
        assert db.execute("SELECT COUNT(*) FROM evals").fetchone()[0] == len(rows) + 50


# ---- bytes that rot ------------------------------------------------------------------------------------------

def _flip_a_byte(path: Path, where: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_policy_with_one_flipped_byte_is_refused_by_orad_eval(trained_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run, ignore=shutil.ignore_patterns("attacks", "robust_critic"))
    assert run_cli("eval", str(run), "--episodes", "1").returncode == 0
    for where in (0.3, 0.999):  # a weight, and the checksum itself
        shutil.copy(trained_run / "policy.msgpack", run / "policy.msgpack")
        _flip_a_byte(run / "policy.msgpack", where)
        refused = run_cli("eval", str(run), "--episodes", "1")
        assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
        assert f"orad: error: {run / 'policy.msgpack'}: damaged" in refused.stderr


def test_a_damaged_last_checkpoint_resumes_from_the_previous_one_to_the_same_result(small_dataset_path, short_run,
                                                                                   tmp_path):
    import orad
    from orad.rundir import RunDir

    out = tmp_path / "run"
    command = short_run_command(small_dataset_path, out, checkpoint_every=100)
    # run.json, config.toml, checkpoints @100, @200, @300, @400, killed before the policy's rename: the run
    # holds its last checkpoint (@400) and the one before (@300)
    killed = run_cli(*command, env={"ORAD_KILL_AT": "fileio.before_rename:7"})
    assert killed.returncode == -9, killed.stderr
    _flip_a_byte(out / "checkpoint.msgpack")
    done = run_cli(*command)
    assert done.returncode == 0, done.stderr
    assert "checkpoint.msgpack: damaged" in done.stderr and "from step 300/400 (checkpoint.prev.msgpack" in done.stderr
    rows = sorted((r["step"], r["seed"]) for r in RunDir.at(out).read_metrics())
    assert rows == [(s, seed) for s in range(100, 401, 100) for seed in (0, 1)]  # each exactly once
    for x, y in zip(jax.tree.leaves(orad.load_policy(out).actor_params),
                    jax.tree.leaves(orad.load_policy(short_run).actor_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert (out / "checkpoint.damaged.msgpack").is_file()  # set aside, never made the previous checkpoint


def test_every_network_file_carries_a_checksum_and_a_damaged_one_is_never_read(trained_run, tmp_path):
    from orad import checkpoint
    from orad.errors import RunDirError

    for name in ("policy.msgpack", "checkpoint.msgpack"):
        data = (trained_run / name).read_bytes()
        assert data[-40:-32] == checkpoint.MAGIC
    damaged = tmp_path / "checkpoint.msgpack"
    for cut in (1, 40, 41):  # truncated: inside the checksum, the whole trailer, one byte of the body too
        damaged.write_bytes((trained_run / "checkpoint.msgpack").read_bytes()[:-cut])
        with pytest.raises(RunDirError, match=str(damaged)):
            checkpoint.read_meta(damaged)


def test_a_damaged_robust_critic_cache_is_fitted_again_with_a_warning(trained_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run, ignore=shutil.ignore_patterns("attacks", "robust_critic"))
    command = ("attack", str(run), "--attacks", "robust_critic", "--eps", "0.05", "--episodes", "1", "--json",
               "--rc-transitions", "400", "--rc-episodes", "2", "--rc-fit-steps", "100")
    first = run_cli(*command)
    assert first.returncode == 0, first.stderr
    (cache,) = (run / "robust_critic").glob("*.msgpack")
    _flip_a_byte(cache)
    again = run_cli(*command)
    assert again.returncode == 0 and f"warning: {cache}: damaged" in again.stderr, again.stderr
    assert json.loads(again.stdout)["results"] == json.loads(first.stdout)["results"]  # the same Q_R, refitted


# ---- readers of a store that a sweep is writing ---------------------------------------------------------------

READER = """
import sys, time
from orad.experiments.store import Store
seen = 0
deadline = time.time() + float(sys.argv[2])
while time.time() < deadline:
    store = Store(sys.argv[1], read_only=True)
    counts, evals = store.counts(), store.evals()
    assert sum(counts.values()) == 0 or evals is not None
    seen = max(seen, len(evals))
    store.close()
print(seen)
"""


def test_reports_and_status_read_a_store_while_it_is_written_without_locking_errors(tmp_path):
    store = tmp_path / "results.sqlite"
    writer = subprocess.Popen([sys.executable, "-c", STORE_WRITER, str(store), "0", "3000"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    import time

    while not store.exists():
        time.sleep(0.05)
    readers = [subprocess.Popen([sys.executable, "-c", READER, str(store), "8"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True) for _ in range(3)]
    statuses = []
    while writer.poll() is None:
        status = run_cli("sweep", "--status", "--store", str(store), "--json")
        statuses.append(status)
    assert writer.wait() == 0, writer.stderr.read()
    for reader in readers:
        out, err = reader.communicate(timeout=60)
        assert reader.returncode == 0 and "locked" not in err, err
        assert int(out) > 0
    assert statuses and all(s.returncode == 0 and "locked" not in s.stderr for s in statuses), statuses[-1].stderr
    counts = [json.loads(s.stdout)["evals"] for s in statuses]
    assert counts == sorted(counts)  # each a consistent snapshot: never fewer rows than an earlier one
