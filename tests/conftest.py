"""Shared fixtures: an isolated $ORAD_HOME, a small built D4RL-protocol dataset, and one short trained run."""

from __future__ import annotations

import os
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


@pytest.fixture(scope="session")
def small_dataset_path(tmp_path_factory) -> Path:
    """hopper-medium as `orad data build` makes it from the committed zoo, cut to 6000 transitions (Hopper-v5,
    D4RL format: SAC's sampled actions, terminals where the hopper falls, timeouts at 1000 steps)."""
    from orad.data import builder

    return builder.build("hopper-medium", tmp_path_factory.mktemp("data") / "hopper-small.hdf5", transitions=6000)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, small_dataset_path) -> Path:
    """TD3+BC trained for 2000 steps on two seeds (one vmapped program), with a 2-point learning curve."""
    import orad

    out = tmp_path_factory.mktemp("runs") / "td3bc"
    config = orad.TrainConfig(dataset=str(small_dataset_path), steps=2000, seeds=(0, 1), log_every=500,
                              checkpoint_every=1000, eval_every=1000, eval_episodes=2)
    orad.train(config, out, progress=False, log=lambda _: None)
    return out


def run_cli(*args: str, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """The real `orad` command in a subprocess (same interpreter, same environment)."""
    return subprocess.run([sys.executable, "-m", "orad.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **kwargs.pop("env", {})}, **kwargs)
