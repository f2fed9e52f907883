"""The results store: one SQLite file (WAL mode) holding every training run and evaluation of a sweep.

Crash safety comes from SQLite's transactions: a row changes state only inside a committed transaction, so a
runner killed at any moment leaves every row either as it was or fully updated. Workers claim jobs with
`BEGIN IMMEDIATE` (one writer at a time), so two runners on one store never take the same job; a job whose
worker died is handed out again, and its training resumes from its own checkpoint. "Died" means: on this
host (this boot of it), its process is gone; on another host (a Ray cluster, or the machine a committed store
came from), it has not reported for STALE_S seconds (workers report every minute).

    runs   key (the job's hash) | spec | label | config (JSON) | seed | status pending/running/done/failed |
           attempts | worker | started | finished | wall_clock_s | updates_per_s | run_dir | error |
           curve (JSON [[step, return, normalized score], ...]: the learning curve, when the spec asks for one) |
           heartbeat (last report of the worker running it) |
           data (JSON: the dataset it trained on: source, transitions, sha256, zoo version when built by orad) |
           machine (where it trained, orad.machine.describe(); NULL for runs finished before it was recorded)
    evals  run_key | attack | eps | episodes | return_mean | normalized_mean | normalized (JSON list) |
           wall_clock_s | protocol (JSON: episodes, PGD steps, step size) |
           policy (digest of the evaluated policy, Policy.digest; '' in stores written before it)
           -- one row per (run, attack, eps)
"""

from __future__ import annotations

import functools
import json
import os
import socket
import sqlite3
import time
from dataclasses import asdict
from pathlib import Path

from orad.errors import ConfigError
from orad.faults import kill_point
from orad.experiments.spec import TrainJob, canonical_protocol

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    key TEXT PRIMARY KEY, spec TEXT NOT NULL, label TEXT NOT NULL, config TEXT NOT NULL, seed INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('pending', 'running', 'done', 'failed')),
    attempts INTEGER NOT NULL DEFAULT 0, worker TEXT, started REAL, finished REAL,
    wall_clock_s REAL, updates_per_s REAL, run_dir TEXT, error TEXT, curve TEXT, heartbeat REAL, data TEXT,
    machine TEXT
);
CREATE TABLE IF NOT EXISTS evals (
    run_key TEXT NOT NULL REFERENCES runs(key), attack TEXT NOT NULL, eps REAL NOT NULL, episodes INTEGER NOT NULL,
    return_mean REAL NOT NULL, normalized_mean REAL NOT NULL, normalized TEXT NOT NULL, wall_clock_s REAL,
    protocol TEXT NOT NULL DEFAULT '', policy TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (run_key, attack, eps)
);
"""


@functools.cache  # fixed for the process's life; claims and --status ask it once per running row
def this_host() -> str:
    """This machine's name in the store: its hostname and boot id. Machines lent to successive sessions share a
    hostname, and a store committed on one and resumed on the next would otherwise take an old claim's pid,
    alive by chance on the new machine, for its worker; another boot's claim is judged by its heartbeat instead."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip().replace("-", "")[:8]
    except OSError:  # not Linux: the hostname alone
        return socket.gethostname()
    return f"{socket.gethostname()}@{boot}"


def this_worker() -> str:
    return f"{this_host()}:{os.getpid()}"


STALE_S = 300.0  # a worker on another host that has not reported for this long is taken for dead


def on_this_host(worker: str | None) -> bool:
    """Whether a claim ('host@boot:pid') was made by a process of this host, in this boot."""
    return bool(worker) and ":" in worker and worker.rsplit(":", 1)[0] == this_host()


def run_alive(run: dict) -> bool:
    """Whether the worker of a stored run row (Store.runs()) still runs it, judged as `claim_group` judges it."""
    return _alive(run.get("worker"), max(run.get("started") or 0, run.get("heartbeat") or 0) or None)


def _alive(worker: str | None, last_seen: float | None) -> bool:
    """Whether a job's worker is still running: on this host, whether its process exists; on another host
    (a Ray cluster), whether it has reported (claim or heartbeat) within STALE_S seconds."""
    if not worker or ":" not in worker:
        return False
    if not on_this_host(worker):
        return last_seen is not None and time.time() - last_seen < STALE_S
    try:
        os.kill(int(worker.rsplit(":", 1)[1]), 0)
    except (ProcessLookupError, ValueError):
        return False
    except PermissionError:
        return True
    return True


class Store:
    def __init__(self, path: str | os.PathLike, read_only: bool = False):
        """Open (or create) the store at `path`. `read_only` opens an existing store for reading only: the file
        is never changed (no schema upgrade), as a report of a committed store must leave it as it was."""
        self.path = Path(path)
        if read_only:
            try:
                self._db = sqlite3.connect(f"file:{self.path.resolve()}?mode=ro", uri=True, timeout=60)
                self._db.execute("SELECT 1 FROM runs LIMIT 1")
            except (sqlite3.DatabaseError, OSError) as err:
                raise ConfigError(f"{self.path}: not a usable results store ({err})") from None
            self._db.row_factory = sqlite3.Row
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, timeout=60, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(SCHEMA)
            # stores written by earlier versions: add the columns they lack
            for table, column, kind in (("runs", "curve", "TEXT"), ("runs", "heartbeat", "REAL"), ("runs", "data", "TEXT"),
                                        ("runs", "machine", "TEXT"),
                                        ("evals", "protocol", "TEXT NOT NULL DEFAULT ''"),
                                        ("evals", "policy", "TEXT NOT NULL DEFAULT ''")):
                if column not in {row[1] for row in self._db.execute(f"PRAGMA table_info({table})")}:
                    self._db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")
        except (sqlite3.DatabaseError, OSError) as err:
            self._raise_if_full(err, "the store's committed rows are intact")
            raise ConfigError(f"{self.path}: not a usable results store ({err})") from None
        self._db.row_factory = sqlite3.Row

    def close(self) -> None:
        self._db.close()

    def _transaction(self):
        store = self

        class _Tx:
            def __enter__(self):
                try:
                    store._db.execute("BEGIN IMMEDIATE")
                except sqlite3.OperationalError as err:
                    store._raise_if_full(err)
                    raise
                return store._db

            def __exit__(self, kind, value, tb):
                kill_point("store.before_commit")
                try:
                    if kind is not None:
                        store._db.execute("ROLLBACK")
                        if isinstance(value, sqlite3.OperationalError):
                            store._raise_if_full(value)
                        return False
                    store._db.execute("COMMIT")
                except sqlite3.OperationalError as err:  # COMMIT itself can run out of room (the WAL grows)
                    if store._db.in_transaction:
                        store._db.execute("ROLLBACK")
                    store._raise_if_full(err)
                    raise
                return False

        return _Tx()

    def _raise_if_full(self, err: BaseException, kept: str = "every committed row is intact (this transaction "
                       "was rolled back)") -> None:
        from orad import fileio

        # SQLite reports a full disk as SQLITE_FULL, except where it fails to create or grow its -wal/-shm files
        # (a plain "disk I/O error"): then the folder's free space tells.
        full = fileio.is_out_of_space(err) or ("disk i/o error" in str(err).lower()
                                               and 0 <= fileio.free_bytes(self.path.parent) < 1 << 20)
        if full:
            raise fileio.out_of_space(self.path, err, kept) from None

    def add_jobs(self, spec_name: str, jobs: list[TrainJob]) -> int:
        """Insert jobs not yet in the store (as pending); returns how many were new."""
        with self._transaction() as db:
            before = db.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
            db.executemany(
                "INSERT OR IGNORE INTO runs (key, spec, label, config, seed, status) VALUES (?, ?, ?, ?, ?, 'pending')",
                [(j.key, spec_name, j.label, json.dumps(asdict(j), sort_keys=True), j.seed) for j in jobs],
            )
            return db.execute("SELECT COUNT(*) FROM runs").fetchone()[0] - before

    def claim(self, worker: str | None = None, keys: list[str] | None = None) -> TrainJob | None:
        """Mark one pending job (or one whose worker died) as running for `worker`; None when none is left."""
        jobs = self.claim_group(worker, keys, width=1)
        return jobs[0] if jobs else None

    def claim_group(self, worker: str | None = None, keys: list[str] | None = None, width: int = 1,
                    first: frozenset[str] = frozenset()) -> list[TrainJob]:
        """Like `claim`, for up to `width` jobs that differ only in seed and lambda (they can train as one
        vmapped program): the first claimable job and its first claimable mates, in one transaction. Jobs are
        taken in the order they were added, those whose keys are in `first` before all others."""
        worker = worker or this_worker()
        with self._transaction() as db:
            rows = db.execute("SELECT key, config, status, worker, MAX(COALESCE(started, 0), COALESCE(heartbeat, 0)) "
                              "AS seen FROM runs WHERE status IN ('pending', 'running') ORDER BY rowid").fetchall()
            rows.sort(key=lambda row: row["key"] not in first)  # stable: the added order within each part
            claimed: list[TrainJob] = []
            for row in rows:
                if keys is not None and row["key"] not in keys:
                    continue
                if row["status"] == "running" and _alive(row["worker"], row["seen"]):
                    continue
                job = TrainJob.from_stored(json.loads(row["config"]))
                if claimed and job.group != claimed[0].group:
                    continue
                now = time.time()
                db.execute("UPDATE runs SET status='running', worker=?, started=?, heartbeat=?, attempts=attempts+1 "
                           "WHERE key=?", (worker, now, now, row["key"]))
                claimed.append(job)
                if len(claimed) == width:
                    break
            return claimed

    def beat(self, key: str, worker: str | None = None) -> None:
        """Report that `worker` is still running `key` (see STALE_S)."""
        with self._transaction() as db:
            db.execute("UPDATE runs SET heartbeat=? WHERE key=? AND worker=? AND status='running'",
                       (time.time(), key, worker or this_worker()))

    def finish(self, key: str, wall_clock_s: float, updates_per_s: float, run_dir: str,
               curve: list[tuple[int, float, float]] | None = None, data: dict | None = None,
               machine: str | None = None) -> None:
        with self._transaction() as db:
            db.execute("UPDATE runs SET status='done', finished=?, wall_clock_s=?, updates_per_s=?, run_dir=?, "
                       "error=NULL, curve=?, data=?, machine=? WHERE key=?",
                       (time.time(), wall_clock_s, updates_per_s, run_dir, json.dumps(curve or []),
                        json.dumps(data) if data else None, machine, key))

    def fail(self, key: str, error: str) -> None:
        with self._transaction() as db:
            db.execute("UPDATE runs SET status='failed', finished=?, error=? WHERE key=?", (time.time(), error, key))

    def record_eval(self, key: str, attack: str, eps: float, episodes: int, return_mean: float,
                    normalized: list[float], wall_clock_s: float, protocol: str = "", policy: str = "") -> None:
        """Store one evaluation; `protocol` names how it was made (e.g. PGD steps and step size), so that a
        spec with other settings evaluates again instead of reusing it; `policy` is the evaluated policy's
        digest (see drop_evals_of_other_policies)."""
        with self._transaction() as db:
            db.execute("INSERT OR REPLACE INTO evals (run_key, attack, eps, episodes, return_mean, normalized_mean, "
                       "normalized, wall_clock_s, protocol, policy) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (key, attack, eps, episodes, return_mean, sum(normalized) / len(normalized),
                        json.dumps(normalized), wall_clock_s, protocol, policy))

    def drop_evals_of_other_policies(self, key: str, policy: str) -> int:
        """Delete the evaluations of `key` not made of the policy with digest `policy` (those of an earlier
        training of the run, e.g. one on another machine whose run directory is gone, and those of a store
        written before digests, which cannot be told apart); returns how many. Called before a run is
        evaluated, so every evaluation of a finished run is of one policy."""
        with self._transaction() as db:
            return db.execute("DELETE FROM evals WHERE run_key=? AND policy!=?", (key, policy)).rowcount

    def reopen_incomplete(self, keys: list[str], wanted) -> int:
        """Mark finished runs among `keys` that lack any wanted (attack, eps, protocol) evaluation as pending
        again (their training is finished, so only the missing evaluations run); returns how many. `wanted` is
        one list for every run or a function of the run's key giving its list."""
        wanted_of = wanted if callable(wanted) else (lambda _key: wanted)
        with self._transaction() as db:
            done = {r[0] for r in db.execute("SELECT key FROM runs WHERE status='done'")}
            have: dict = {}
            for run_key, attack, eps, protocol in db.execute("SELECT run_key, attack, eps, protocol FROM evals"):
                have.setdefault(run_key, set()).add((attack, eps, canonical_protocol(attack, protocol)))
            stale = [k for k in keys if k in done and not {(a, e, canonical_protocol(a, p)) for a, e, p in
                                                           wanted_of(k)} <= have.get(k, set())]
            db.executemany("UPDATE runs SET status='pending' WHERE key=?", [(k,) for k in stale])
        return len(stale)

    def has_eval(self, key: str, attack: str, eps: float, protocol: str = "") -> bool:
        """Whether `key` has an evaluation under (attack, eps) made as `protocol` says (legacy protocols are
        read in today's terms: spec.canonical_protocol)."""
        rows = self._db.execute("SELECT protocol FROM evals WHERE run_key=? AND attack=? AND eps=?",
                                (key, attack, eps)).fetchall()
        wanted = canonical_protocol(attack, protocol)
        return any(canonical_protocol(attack, row[0]) == wanted for row in rows)

    def snapshot(self):
        """A read transaction: every query inside sees the store as of one moment (WAL readers never block
        the writer, nor it them)."""
        import contextlib

        @contextlib.contextmanager
        def reading():
            self._db.execute("BEGIN")
            try:
                yield self
            finally:
                self._db.execute("COMMIT")

        return reading()

    def counts(self) -> dict[str, int]:
        rows = self._db.execute("SELECT status, COUNT(*) FROM runs GROUP BY status").fetchall()
        return {status: 0 for status in ("pending", "running", "done", "failed")} | {r[0]: r[1] for r in rows}

    def runs(self) -> list[dict]:
        return [dict(r) for r in self._db.execute("SELECT * FROM runs ORDER BY rowid")]

    def evals(self) -> list[dict]:
        return [dict(r) for r in self._db.execute("SELECT * FROM evals ORDER BY run_key, attack, eps")]
