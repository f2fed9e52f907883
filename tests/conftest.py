"""Shared fixtures: an isolated $ORAD_HOME, a small built D4RL-protocol dataset, and two short trained runs (one
that learned a little, one to compare killed-and-resumed runs with), each built once per test session."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def orad_home(tmp_path_factory) -> Path:
    """Every test session gets its own cache, so tests never read a user's datasets. Its compiled programs are
    kept there for every process the session starts, including those a test gives another ORAD_HOME (a second
    "machine"), which would otherwise compile everything again."""
    home = tmp_path_factory.mktemp("orad_home")
    os.environ["ORAD_HOME"] = str(home)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(home / "jax-cache")
    return home


def _built_once(tmp_path_factory, name: str, build) -> Path:
    """`build(folder)` run once per test session, whatever the number of pytest-xdist workers: the first
    worker to ask builds it in a folder all of them share (under a file lock), the others wait for it. The
    artifacts are deterministic, so which worker builds them changes nothing."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):  # no xdist: this process is the session
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    from filelock import FileLock

    folder = tmp_path_factory.getbasetemp().parent / name  # the session's folder, above each worker's
    with FileLock(f"{folder}.lock"):
        if not (folder / ".built").is_file():
            shutil.rmtree(folder, ignore_errors=True)  # a build that failed in another worker
            folder.mkdir()
            build(folder)
            (folder / ".built").touch()
    return folder


@pytest.fixture(scope="session")
def small_dataset_path(tmp_path_factory) -> Path:
    """hopper-medium as `orad data build` makes it from the committed zoo, cut to 6000 transitions (Hopper-v5,
    D4RL format: SAC's sampled actions, terminals where the hopper falls, timeouts at 1000 steps). Built once
    for the session's workers and only read by the tests."""
    from orad.data import builder

    def build(folder: Path) -> None:
        builder.build("hopper-medium", folder / "hopper-small.hdf5", transitions=6000)

    return _built_once(tmp_path_factory, "data", build) / "hopper-small.hdf5"


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, small_dataset_path) -> Path:
    """TD3+BC trained for 2000 steps on two seeds (one vmapped program), with a 2-point learning curve. Trained
    once for the session's workers; each worker gets its own copy, since tests add attack reports and Q_R
    caches to it."""
    import orad

    def build(folder: Path) -> None:
        config = orad.TrainConfig(dataset=str(small_dataset_path), steps=2000, seeds=(0, 1), log_every=500,
                                  checkpoint_every=1000, eval_every=1000, eval_episodes=2)
        orad.train(config, folder / "td3bc", progress=False, log=lambda _: None)

    trained = _built_once(tmp_path_factory, "trained", build) / "td3bc"
    out = tmp_path_factory.mktemp("runs") / "td3bc"
    shutil.copytree(trained, out)
    return out


SHORT_RUN = dict(steps=400, seeds=(0, 1), log_every=100, checkpoint_every=200, eval_every=200, eval_episodes=2)


@pytest.fixture(scope="session")
def short_run(tmp_path_factory, small_dataset_path) -> Path:
    """TD3+BC for 400 steps on two seeds, checkpointed twice: the uninterrupted result that the kill-and-resume
    tests compare with bit for bit (they need the same run, not a policy that learned anything). Trained once
    for the session's workers; tests only read it."""
    import orad

    def build(folder: Path) -> None:
        orad.train(orad.TrainConfig(dataset=str(small_dataset_path), **SHORT_RUN), folder / "td3bc", progress=False,
                   log=lambda _: None)

    return _built_once(tmp_path_factory, "short", build) / "td3bc"


def short_run_command(dataset: Path, out: Path, **changes) -> tuple[str, ...]:
    """`orad train` with the settings of `short_run` (as changed), for the CLI side of those comparisons."""
    settings = {**SHORT_RUN, **changes}
    return ("train", "--dataset", str(dataset), "--steps", str(settings["steps"]),
            "--seeds", ",".join(map(str, settings["seeds"])), "--log-every", str(settings["log_every"]),
            "--checkpoint-every", str(settings["checkpoint_every"]), "--eval-every", str(settings["eval_every"]),
            "--eval-episodes", str(settings["eval_episodes"]), "--out", str(out))


def run_cli(*args: str, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """The real `orad` command in a subprocess (same interpreter, same environment)."""
    return subprocess.run([sys.executable, "-m", "orad.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **kwargs.pop("env", {})}, **kwargs)
