"""Evaluation in real Hopper-v5 environments: reproducible, correctly normalized, better than random."""

from __future__ import annotations

import json

import numpy as np
import pytest

import orad
from conftest import run_cli
from orad.envs import ENVS, get_env, make_env
from orad.scores import normalized_score

pytestmark = pytest.mark.slow


def test_normalized_score_uses_the_d4rl_constants():
    hopper = get_env("Hopper-v5")
    np.testing.assert_allclose(normalized_score(hopper, [-20.272305, 3234.3]), [0.0, 100.0])
    walker = get_env("walker2d-v2")
    np.testing.assert_allclose(normalized_score(walker, 1.629008 + (4592.3 - 1.629008) / 2), 50.0)
    assert get_env("halfcheetah").gym_id == "HalfCheetah-v5"


def _random_policy_return(episodes: int, env_seed: int) -> float:
    env = make_env(ENVS["hopper"])
    rng = np.random.default_rng(0)
    total = 0.0
    for e in range(episodes):
        env.reset(seed=env_seed + e)
        while True:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 3))
            total += reward
            if terminated or truncated:
                break
    return total / episodes


def test_evaluation_is_reproducible_and_beats_a_random_policy(trained_run):
    policy = orad.load_policy(trained_run)
    first = orad.evaluate(policy, episodes=4)
    second = orad.evaluate(policy, episodes=4)
    np.testing.assert_array_equal(first.returns, second.returns)
    assert first.returns.shape == (2, 4)
    np.testing.assert_allclose(first.normalized, normalized_score(ENVS["hopper"], first.returns))
    other = orad.evaluate(policy, episodes=4, env_seed=777)
    assert not np.array_equal(first.returns, other.returns)  # the seeds really set the start states
    random_score = normalized_score(ENVS["hopper"], _random_policy_return(4, 12345))
    assert first.normalized.mean() > random_score + 5, (first.normalized.mean(), random_score)


def test_cli_train_then_eval_end_to_end(small_dataset_path, tmp_path):
    out = tmp_path / "run"
    trained = run_cli("train", "--dataset", str(small_dataset_path), "--steps", "1000", "--seed", "3",
                      "--log-every", "500", "--checkpoint-every", "500", "--out", str(out), "--json", "--no-progress")
    assert trained.returncode == 0, trained.stderr
    summary = json.loads(trained.stdout)
    assert summary["steps"] == 1000 and summary["seeds"] == [3] and summary["resumed_from"] is None
    evaluated = run_cli("eval", str(out), "--episodes", "3", "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    report = json.loads(evaluated.stdout)
    returns = np.asarray(report["returns"])
    assert returns.shape == (1, 3)
    np.testing.assert_allclose(report["normalized"], normalized_score(ENVS["hopper"], returns))
    np.testing.assert_allclose(report["return_mean"], returns.mean())
    assert (out / "eval_3ep_seed12345.json").is_file()
    table = run_cli("eval", str(out), "--episodes", "3")
    assert f"{returns.mean():.1f}" in table.stdout  # the table shows the same numbers as the JSON
