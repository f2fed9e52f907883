"""A real two-node Ray cluster on this machine (a head and a second `ray start --address` node on loopback, each
with one CPU), a sweep across both; the second node is SIGKILLed (its raylet and its workers) while it holds a
running job, and the sweep ends on the head with every run and evaluation exactly once, equal bit for bit to
the single-machine store. Then the head's driver is killed and started again against the same cluster."""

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

import pytest

from conftest import run_cli
from test_sweep import SPEC, _contents

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")
RAY = str(Path(sys.executable).parent / "ray")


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


def test_a_sweep_survives_losing_a_node_and_its_drivers_death(cluster, small_dataset_path, tmp_path):
    address, second_raylet = cluster
    spec = tmp_path / "tiny.toml"
    spec.write_text(SPEC.format(dataset=small_dataset_path))

    # The single-machine reference.
    local = tmp_path / "local" / "results.sqlite"
    assert run_cli("sweep", str(spec), "--store", str(local), "--workers", "2", timeout=600).returncode == 0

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
    assert _contents(store) == _contents(local)  # the same numbers, bit for bit

    # The driver killed mid-way (its tasks die with it), then started again against the same cluster.
    again = tmp_path / "driver" / "results.sqlite"
    sweep = _sweep(spec, again, address)
    _wait_for(lambda: _running(again), 300, "a running job")
    os.killpg(sweep.pid, signal.SIGKILL)
    sweep.wait(timeout=60)
    done = run_cli("sweep", str(spec), "--store", str(again), "--workers", "1", "--backend", "ray", "--address",
                   address, "--json", timeout=900)
    assert done.returncode == 0 and json.loads(done.stdout)["done"] == 4, done.stderr
    assert _contents(again) == _contents(local)
