"""Training end to end: run directory contents, policy loading, resume after SIGKILL, refusals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import orad

from orad.data import d4rl
from orad.errors import RunDirError
from orad.rundir import RunDir

pytestmark = pytest.mark.slow


def test_run_directory_holds_metrics_checkpoint_policy_and_result(trained_run):
    run = RunDir.at(trained_run)
    rows = run.read_metrics()
    assert sorted((r["step"], r["seed"]) for r in rows) == [(s, seed) for s in (500, 1000, 1500, 2000) for seed in (0, 1)]
    for row in rows:
        for key in ("critic_loss", "actor_loss", "q_mean", "bc_term", "steps_per_s"):
            assert np.isfinite(row[key])
    result = json.loads(run.result_file.read_text())
    assert result["steps"] == 2000 and result["seeds"] == [0, 1] and result["updates_per_s"] > 0
    from flax import serialization

    assert serialization.msgpack_restore(run.checkpoint_file.read_bytes())["meta"]["step"] == 2000


def test_policy_acts_on_raw_observations(trained_run, small_dataset_path):
    policy = orad.load_policy(trained_run)
    dataset = d4rl.read(small_dataset_path)
    mean, std = dataset.observation_stats()
    np.testing.assert_allclose(policy.obs_mean, mean)
    np.testing.assert_allclose(policy.obs_std, std)
    raw = dataset.observations[:7]
    for seed_index in (0, 1):
        params = jax.tree.map(lambda p: p[seed_index], policy.actor_params)
        expected = policy.algo.act(policy.algo_config, params, (raw - mean) / std, jax.random.key(0))
        np.testing.assert_allclose(policy.act(raw, seed_index), expected, rtol=1e-5, atol=1e-6)
    assert policy(raw[0]).shape == (3,)
    assert np.abs(policy(raw)).max() <= 1.0


def test_the_learning_curve_is_a_clean_evaluation_every_eval_every_steps(trained_run):
    rows = RunDir.at(trained_run).read_metrics()
    curve = [r for r in rows if "eval_normalized" in r]
    assert sorted((r["step"], r["seed"]) for r in curve) == [(1000, 0), (1000, 1), (2000, 0), (2000, 1)]
    final = orad.evaluate(orad.load_policy(trained_run), episodes=2)  # the same episodes, the final networks
    for r in curve[-2:]:
        assert r["eval_return"] == pytest.approx(final.returns[r["seed"]].mean(), rel=1e-6)
        assert r["eval_normalized"] == pytest.approx(final.normalized[r["seed"]].mean(), rel=1e-6)
    identity = json.loads((Path(trained_run) / "run.json").read_text())["identity"]["train"]
    assert "eval_every" not in identity  # evaluating more or less often does not make it another run


def test_rerunning_a_finished_run_reports_it_without_training(trained_run, small_dataset_path):
    before = RunDir.at(trained_run).result_file.read_bytes()
    messages = []
    config = orad.TrainConfig(dataset=str(small_dataset_path), steps=2000, seeds=(0, 1), log_every=500,
                              checkpoint_every=1000)
    result = orad.train(config, trained_run, progress=False, log=messages.append)
    assert "already finished" in messages[-1] and result.steps == 2000
    assert RunDir.at(trained_run).result_file.read_bytes() == before


def test_a_different_run_in_the_same_directory_is_refused(trained_run, small_dataset_path):
    config = orad.TrainConfig(dataset=str(small_dataset_path), steps=4000, seeds=(0, 1), log_every=500,
                              checkpoint_every=1000)
    with pytest.raises(RunDirError, match="holds a different run .*steps: 2000 there, 4000 now"):
        orad.train(config, trained_run, progress=False, log=lambda _: None)


def _train_command(dataset: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "orad.cli", "train", "--dataset", str(dataset), "--steps", "2000", "--seeds", "0,1",
            "--log-every", "250", "--checkpoint-every", "500", "--out", str(out), "--no-progress", "--json"]


def _checkpoint_step(run: RunDir) -> int:
    try:
        from flax import serialization

        return int(serialization.msgpack_restore(run.checkpoint_file.read_bytes())["meta"]["step"])
    except (FileNotFoundError, ValueError, KeyError):
        return 0


def test_sigkill_then_same_command_resumes_and_matches_an_uninterrupted_run(small_dataset_path, tmp_path):
    killed = RunDir.at(tmp_path / "killed")
    process = subprocess.Popen(_train_command(small_dataset_path, killed.path), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while _checkpoint_step(killed) < 1000 and time.time() < deadline and process.poll() is None:
        time.sleep(0.2)
    assert process.poll() is None, "training finished before it could be killed"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    killed_at = _checkpoint_step(killed)
    assert 1000 <= killed_at < 2000 and not killed.finished

    resumed = subprocess.run(_train_command(small_dataset_path, killed.path), capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {killed.path} from step {killed_at}/2000" in resumed.stderr
    assert json.loads(resumed.stdout)["resumed_from"] == killed_at

    steps = sorted((r["step"], r["seed"]) for r in killed.read_metrics())
    assert steps == [(s, seed) for s in range(250, 2001, 250) for seed in (0, 1)]  # each exactly once

    clean = RunDir.at(tmp_path / "clean")
    uninterrupted = subprocess.run(_train_command(small_dataset_path, clean.path), capture_output=True, text=True,
                                   timeout=300)
    assert uninterrupted.returncode == 0, uninterrupted.stderr
    a, b = orad.load_policy(killed.path), orad.load_policy(clean.path)
    for x, y in zip(jax.tree.leaves(a.actor_params), jax.tree.leaves(b.actor_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # bit for bit
    losses = lambda run: [(r["step"], r["seed"], r["critic_loss"]) for r in sorted(  # noqa: E731
        run.read_metrics(), key=lambda r: (r["step"], r["seed"]))]
    assert losses(killed) == losses(clean)
