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
    from orad import machine

    assert result["machine"] == machine.describe() and " cores" in result["machine"]  # where it trained
    # The steady rate: the median of the logged chunks' rates, summed over the two seeds.
    chunk_rates = [r["steps_per_s"] for r in rows if r["seed"] == 0]
    assert result["updates_per_s"] == pytest.approx(2 * np.median(chunk_rates))
    from orad import checkpoint

    assert checkpoint.read_meta(run.checkpoint_file)["step"] == 2000  # the last two checkpoints are kept
    assert checkpoint.read_meta(run.previous_checkpoint_file)["step"] == 1000


def test_a_pause_mid_run_does_not_lower_the_reported_training_rate(tmp_path):
    """A process stopped during one chunk (SIGSTOP, a suspend) makes that chunk slow; the run's updates/s is the
    median chunk rate, so it stays the steady rate, while wall_clock_s keeps the whole time."""
    from orad.training import _steady_rate

    run = RunDir.at(tmp_path)
    rows = [{"step": 1000 * (i + 1), "seed": seed, "steps_per_s": rate}
            for i, rate in enumerate([150.0, 300.0, 310.0, 1.0, 305.0]) for seed in (3, 4)]  # 1.0: paused
    run.append_metrics(rows)
    assert _steady_rate(run, 5000, (3, 4), elapsed=1000.0) == pytest.approx(2 * 300.0)
    assert _steady_rate(RunDir.at(tmp_path / "no-metrics"), 5000, (3,), elapsed=100.0) == pytest.approx(50.0)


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


def test_a_finished_run_reports_todays_steady_rate_even_if_its_result_file_holds_an_older_one(
        trained_run, small_dataset_path, tmp_path):
    """A run finished under the old rule (a mean over the whole loop, pauses counted) keeps that number in its
    result file; reported again (a sweep reopening it for a new evaluation) it gives the median rule's rate, so
    the sweep's store is not set back to the stale one (it was, for five paper-cpu runs, on 2026-12-16)."""
    import shutil

    run_path = tmp_path / "old-rule"
    shutil.copytree(trained_run, run_path)
    run = RunDir.at(run_path)
    stale = {**json.loads(run.result_file.read_text()), "updates_per_s": 17.5}
    run.result_file.write_text(json.dumps(stale))
    config = orad.TrainConfig(dataset=str(small_dataset_path), steps=2000, seeds=(0, 1), log_every=500,
                              checkpoint_every=1000)
    result = orad.train(config, run_path, progress=False, log=lambda _: None)
    chunk_rates = [r["steps_per_s"] for r in run.read_metrics() if r["seed"] == 0]
    assert result.updates_per_s == pytest.approx(2 * np.median(chunk_rates)) and result.updates_per_s != 17.5
    assert json.loads(run.result_file.read_text()) == stale  # the finished run's files are left as they were


def test_a_different_run_in_the_same_directory_is_refused(trained_run, small_dataset_path):
    config = orad.TrainConfig(dataset=str(small_dataset_path), steps=4000, seeds=(0, 1), log_every=500,
                              checkpoint_every=1000)
    with pytest.raises(RunDirError, match="holds a different run .*steps: 2000 there, 4000 now"):
        orad.train(config, trained_run, progress=False, log=lambda _: None)


def test_runs_differing_in_seed_and_lambda_train_as_one_vmapped_program_with_their_separate_numbers(
        small_dataset_path, tmp_path, monkeypatch):
    """The GPU path: three defended runs (lambda 1 and 5 on seed 0, lambda 1 on seed 1) as one program; each
    member's directory is what `train` alone makes of it, with the numbers of the separate run."""
    from orad.algos.td3bc import TD3BCConfig
    from orad.defenses import DefenseConfig
    from orad.errors import ConfigError
    from orad.training import train_vmapped

    def config(seed, lam, steps=40):  # few steps: float rounding of the wider program has not grown yet
        return orad.TrainConfig(dataset=str(small_dataset_path), steps=steps, seeds=(seed,), log_every=20,
                                checkpoint_every=20, algo_config=TD3BCConfig(hidden=(64, 64)),
                                defense=DefenseConfig(kind="actor", lam=lam))

    members = [config(0, 1.0), config(0, 5.0), config(1, 1.0)]
    outs = [tmp_path / f"member{i}" for i in range(3)]
    messages = []
    results = train_vmapped(members, outs, tmp_path / "groups", log=messages.append)
    assert "as one vmapped program" in messages[0] and not any((tmp_path / "groups").iterdir())
    assert [r.seeds for r in results] == [(0,), (0,), (1,)] and all(r.steps == 40 for r in results)

    alone = orad.train(members[1], tmp_path / "alone", progress=False, log=lambda _: None)
    vmapped, separate = orad.load_policy(outs[1]), orad.load_policy(alone.run_dir)
    assert json.loads((outs[1] / "run.json").read_text()) == json.loads((alone.run_dir / "run.json").read_text())
    for x, y in zip(jax.tree.leaves(vmapped.actor_params), jax.tree.leaves(separate.actor_params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    rows = RunDir.at(outs[1]).read_metrics()
    assert [(r["step"], r["seed"]) for r in rows] == [(20, 0), (40, 0)]
    for row, ref in zip(rows, RunDir.at(alone.run_dir).read_metrics()):
        assert row["defense_penalty"] == pytest.approx(ref["defense_penalty"], rel=1e-4)
    # lambda matters: the two seed-0 members share their initialization but not their result
    a, b = (jax.tree.leaves(orad.load_policy(o).actor_params)[0] for o in outs[:2])
    assert not np.allclose(np.asarray(a), np.asarray(b))

    messages.clear()  # each member is a finished run: train (and train_vmapped) leave it as it is
    assert orad.train(members[0], outs[0], progress=False, log=messages.append).steps == 40
    assert "already finished" in messages[-1]
    with pytest.raises(ConfigError, match="differ only in their"):
        train_vmapped([config(0, 1.0), config(1, 1.0, steps=60)], [tmp_path / "x", tmp_path / "y"], tmp_path / "g")

    # A diverging group names the member by seed and lambda: seed 0 alone would not say which one.
    from orad.training import DivergenceError

    monkeypatch.setenv("ORAD_NAN_AT_STEP", "20")
    with pytest.raises(DivergenceError, match=r"for member 0 \(seed 0, lambda 1\) by step 20"):
        train_vmapped(members[:2], [tmp_path / "d0", tmp_path / "d1"], tmp_path / "dg", log=lambda _: None)


def test_a_run_dir_of_orad_0_2_is_read_with_the_defense_conventions_it_used(tmp_path):
    """run.json written before the convention fields existed: the same run under 0.2's conventions re-enters
    it; the authors' conventions (today's defaults) are another run and are refused, never silently mixed."""
    from orad import fileio
    from orad.defenses import CONVENTIONS, DefenseConfig
    from orad.errors import RunDirError
    from orad.rundir import RunDir
    from orad.training import _defense_identity, _upgrade_identity

    legacy = DefenseConfig(kind="critic", critic_reduce="sum", clean_target="through",
                           actor_divergence="squared_distance")
    written_by_0_2 = {k: v for k, v in _defense_identity(legacy).items() if k not in CONVENTIONS}
    run = RunDir.at(tmp_path / "run")
    run.path.mkdir()
    fileio.write_json(run.run_file, {"identity": {"train": {"defense": written_by_0_2}, "env": "hopper"}})
    assert run.claim({"train": {"defense": _defense_identity(legacy)}, "env": "hopper"}, upgrade=_upgrade_identity)
    with pytest.raises(RunDirError, match="holds a different run"):
        run.claim({"train": {"defense": _defense_identity(DefenseConfig(kind="critic"))}, "env": "hopper"},
                  upgrade=_upgrade_identity)
    # undefended runs have no conventions in their identity at all
    assert set(_defense_identity(DefenseConfig())) & set(CONVENTIONS) == set()
