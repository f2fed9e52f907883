"""Training end to end: run directory contents, policy loading, resume after SIGKILL, refusals."""

from __future__ import annotations

import json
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
