"""The D4RL-protocol builder on a real (tiny) SAC run: zoo export, builds, determinism, tampering, kills."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import run_cli
from orad import cli, zoo
from orad.data import builder, d4rl, minari
from orad.errors import DatasetError
from orad.nets import tanh_gaussian_sample

pytestmark = pytest.mark.slow


def test_tanh_gaussian_log_prob_matches_the_change_of_variables():
    mean, log_std = jnp.array([[0.3, -1.0]]), jnp.array([[-0.5, 0.2]])
    action, log_prob = tanh_gaussian_sample(mean, log_std, jax.random.key(0))
    u = np.arctanh(np.asarray(action, np.float64))
    std = np.exp(np.asarray(log_std, np.float64))
    gauss = -0.5 * ((u - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = (gauss - np.log(1 - np.tanh(u) ** 2)).sum()
    np.testing.assert_allclose(float(log_prob[0]), expected, rtol=1e-4)


@pytest.fixture(scope="session")
def sac_run(tmp_path_factory) -> Path:
    """A real online SAC run on Hopper-v5: 3000 steps, a snapshot every 1000."""
    out = tmp_path_factory.mktemp("sac") / "hopper"
    result = run_cli("zoo", "train", "hopper", "--out", str(out), "--total-steps", "3000", "--snapshot-every", "1000",
                     "--checkpoint-every", "1000", "--snapshot-episodes", "2")
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="session")
def test_zoo(sac_run, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("zoo")
    result = run_cli("zoo", "export", str(sac_run), "--episodes", "3", env={"ORAD_ZOO": str(folder)})
    assert result.returncode == 0, result.stderr
    return folder


@pytest.fixture
def use_zoo(test_zoo, monkeypatch):
    monkeypatch.setenv("ORAD_ZOO", str(test_zoo))
    return test_zoo


def test_export_writes_verified_policies_and_a_replay_path(use_zoo):
    manifest = json.loads((use_zoo / "manifest.json").read_text())["envs"]["hopper"]
    assert set(manifest["policies"]) == {"random", "medium", "expert"}
    assert manifest["policies"]["expert"]["step"] == 3000 and manifest["policies"]["random"]["step"] == 0
    for entry in [*manifest["policies"].values(), *manifest["replay_path"]["segments"]]:
        assert zoo.sha256_of(use_zoo / entry["file"]) == entry["sha256"]
    path = manifest["replay_path"]
    assert path["warmup_steps"] + sum(s["steps"] for s in path["segments"]) == path["size"]
    assert path["size"] == manifest["policies"]["medium"]["step"]
    assert manifest["reference_returns"]["expert"] == manifest["policies"]["expert"]["return_mean"]


def _hopper_unhealthy(obs: np.ndarray) -> np.ndarray:
    """Hopper-v5's termination rule, written out: z <= 0.7, |angle| >= 0.2 or any |state| >= 100."""
    z, angle, state = obs[:, 0], obs[:, 1], obs[:, 1:]
    return (z <= 0.7) | (np.abs(angle) >= 0.2) | (np.abs(state) >= 100).any(axis=1)


@pytest.mark.parametrize("name", ["hopper-expert", "hopper-medium-replay"])
def test_a_small_build_is_a_valid_d4rl_file_with_protocol_semantics(name, use_zoo, tmp_path):
    path = builder.build(name, tmp_path / "data.hdf5", transitions=3000, seed=0)
    with h5py.File(path) as f:
        for key in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations",
                    "infos/qpos", "infos/qvel", "infos/action_log_probs"):
            assert key in f, key
        assert f["metadata"].attrs["env_id"] == "hopper"
        qpos = f["infos/qpos"][()]
        log_probs = f["infos/action_log_probs"][()]
    dataset = d4rl.read(path)
    size = min(3000, builder.dataset_size(name))
    assert dataset.size == size and np.isfinite(log_probs).all()
    np.testing.assert_allclose(dataset.observations[:, :5], qpos[:, 1:], atol=1e-5)  # obs = qpos[1:], qvel
    assert not (dataset.terminals & dataset.timeouts).any()
    assert dataset.episode_lengths.max() <= 1000
    # Terminal exactly where the environment's own rule ends the episode; never at a time-limit cut.
    np.testing.assert_array_equal(dataset.terminals, _hopper_unhealthy(dataset.next_observations))
    inside = np.setdiff1d(np.arange(dataset.size - 1), dataset.episode_ends)
    np.testing.assert_allclose(dataset.next_observations[inside], dataset.observations[inside + 1])


def test_same_seed_same_bytes_other_seed_other_data(use_zoo, tmp_path):
    a = builder.build("hopper-medium", tmp_path / "a.hdf5", transitions=2000, seed=5)
    b = builder.build("hopper-medium", tmp_path / "b.hdf5", transitions=2000, seed=5)
    c = builder.build("hopper-medium", tmp_path / "c.hdf5", transitions=2000, seed=6)
    assert zoo.sha256_of(a) == zoo.sha256_of(b)
    assert not np.array_equal(d4rl.read(a).actions, d4rl.read(c).actions)


def test_a_tampered_zoo_file_is_refused(test_zoo, tmp_path, monkeypatch, capsys):
    tampered = tmp_path / "zoo"
    shutil.copytree(test_zoo, tampered)
    target = tampered / "hopper" / "expert.msgpack"
    data = bytearray(target.read_bytes())
    data[-5] ^= 0xFF
    target.write_bytes(bytes(data))
    monkeypatch.setenv("ORAD_ZOO", str(tampered))
    assert cli.main(["data", "build", "hopper-expert", "--transitions", "100", "--out", str(tmp_path / "x.hdf5")]) == 2
    err = capsys.readouterr().err
    assert f"zoo file {target} does not match the manifest" in err and "refusing to build" in err
    assert not (tmp_path / "x.hdf5").exists()
    with pytest.raises(DatasetError, match="does not match the manifest"):
        zoo.policy("hopper", "expert")


def test_names_list_and_bad_names(use_zoo, capsys):
    assert cli.main(["data", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = [r["name"] for r in rows]
    assert len(names) == 16 and set(builder.NAMES) <= set(names)
    sizes = {r["name"]: r["transitions"] for r in rows}
    assert sizes["hopper-medium-expert"] == 2_000_000 and sizes["walker2d-expert"] is None  # no walker zoo here
    assert cli.main(["data", "build", "hopper-mediocre"]) == 2
    assert "valid names: hopper-standin, hopper-random" in capsys.readouterr().err
    assert cli.main(["data", "build", "walker2d-expert", "--transitions", "10"]) == 2
    assert "no behaviour policies for walker2d" in capsys.readouterr().err


def test_unusable_cache_is_a_clear_error(use_zoo, tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder should be")  # fails for root too, unlike chmod
    monkeypatch.setenv("ORAD_HOME", str(blocker))
    assert cli.main(["data", "build", "hopper-random"]) == 2
    err = capsys.readouterr().err
    assert f"cannot create the cache folder {blocker / 'datasets'}" in err and "set ORAD_HOME" in err


def test_minari_export_reads_back_identically(use_zoo, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    path = builder.build("hopper-random", tmp_path / "r.hdf5", transitions=1500, seed=0)
    original = d4rl.read(path)
    folder = minari.write(original, "orad/hopper/random-v0")
    copy = minari.read("orad/hopper/random-v0")
    assert folder == tmp_path / "minari" / "orad" / "hopper" / "random-v0"
    for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(copy, key), getattr(original, key), err_msg=key)


def test_minari_reference_scores_round_trip_and_normalize_its_datasets(use_zoo, tmp_path, monkeypatch):
    """The export writes the zoo's v5 random/expert returns as ref_min_score/ref_max_score (Minari's names)
    and an eval_env_spec; reading it back, `orad data info` normalizes against them, labelled, and not
    against D4RL's; a Minari dataset without them falls back to D4RL's references."""
    minari_root = tmp_path / "minari"
    env = {"MINARI_DATASETS_PATH": str(minari_root), "ORAD_ZOO": str(use_zoo)}
    path = builder.build("hopper-random", tmp_path / "r.hdf5", transitions=1500, seed=0)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    folder = minari.write(d4rl.read(path), "orad/hopper/random-v0")
    refs = json.loads((use_zoo / "manifest.json").read_text())["envs"]["hopper"]["reference_returns"]
    meta = json.loads((folder / "data" / "metadata.json").read_text())
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (refs["random"], refs["expert"])
    assert json.loads(meta["eval_env_spec"]) == {"id": "Hopper-v5", "max_episode_steps": 1000}
    done = run_cli("data", "info", "orad/hopper/random-v0", "--json", env=env)
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    returns = d4rl.read(path).episode_returns.mean()
    expected = 100 * (returns - refs["random"]) / (refs["expert"] - refs["random"])
    assert info["return_normalized_minari_refs"] == pytest.approx(expected)
    assert "return_normalized_d4rl" not in info and "ref_min_score" in info["minari_ref_scores"]
    del meta["ref_min_score"], meta["ref_max_score"]
    (folder / "data" / "metadata.json").write_text(json.dumps(meta))
    info = json.loads(run_cli("data", "info", "orad/hopper/random-v0", "--json", env=env).stdout)
    assert "return_normalized_d4rl" in info and "return_normalized_minari_refs" not in info


def test_online_sac_resumes_after_sigkill(tmp_path):
    out = tmp_path / "sac"
    cmd = [sys.executable, "-m", "orad.cli", "zoo", "train", "hopper", "--out", str(out), "--total-steps", "2000",
           "--snapshot-every", "1000", "--checkpoint-every", "1000", "--snapshot-episodes", "1"]
    process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (out / "sac_state.msgpack").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not (out / "done").exists()
    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming online SAC on Hopper-v5 from step" in resumed.stderr
    steps = [json.loads(line)["step"] for line in (out / "snapshots.jsonl").read_text().splitlines()]
    assert steps == [1000, 2000]  # each snapshot exactly once
    logged = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert logged == sorted(set(logged)) and logged[-1] == 2000


def test_scores_against_the_v5_references_of_the_zoo(use_zoo, trained_run, capsys):
    from orad.envs import ENVS
    from orad.scores import normalized_score

    refs = json.loads((use_zoo / "manifest.json").read_text())["envs"]["hopper"]["reference_returns"]
    np.testing.assert_allclose(normalized_score(ENVS["hopper"], [refs["random"], refs["expert"]], "v5"), [0, 100])
    assert cli.main(["eval", str(trained_run), "--episodes", "2", "--ref", "v5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["reference"] == "v5"
    expected = normalized_score(ENVS["hopper"], np.asarray(report["returns"]), "v5")
    np.testing.assert_allclose(report["normalized"], expected)


def test_a_committable_bundle_warm_starts_a_long_run(sac_run, tmp_path):
    from orad.data.online_sac import OnlineSACConfig, export_bundle, train_online_sac

    bundle = export_bundle(sac_run, tmp_path / "bundle", snapshot_stride=2000)
    size = sum(f.stat().st_size for f in bundle.rglob("*") if f.is_file())
    assert size < 2_500_000  # networks + logs + one snapshot, no replay buffer
    assert sorted(p.name for p in (bundle / "snapshots").iterdir()) == ["step_00002000.msgpack"]
    out = tmp_path / "continued"
    config = OnlineSACConfig(env="hopper", total_steps=4000, snapshot_every=1000, checkpoint_every=1000,
                             snapshot_episodes=1, refill_steps=500)
    messages = []
    train_online_sac(config, out, log=messages.append, warm_start=bundle)
    assert "warm start of online SAC on Hopper-v5 at step 3000" in messages[0]
    steps = [json.loads(line)["step"] for line in (out / "snapshots.jsonl").read_text().splitlines()]
    assert steps == [2000, 4000]  # the bundle's path snapshot, then the new one
    assert (out / "snapshots" / "step_00002000.msgpack").is_file() and (out / "done").is_file()
    # a bundle whose logs ran past its checkpoint (the run went on after it): those rows are not kept
    with open(bundle / "snapshots.jsonl", "a") as f:
        f.write(json.dumps({"step": 3500, "return_mean": 1.0}) + "\n")
    shutil.copy(bundle / "snapshots" / "step_00002000.msgpack", bundle / "snapshots" / "step_00003500.msgpack")
    again = tmp_path / "continued-again"
    train_online_sac(config, again, log=lambda _: None, warm_start=bundle)
    steps = [json.loads(line)["step"] for line in (again / "snapshots.jsonl").read_text().splitlines()]
    assert steps == [2000, 4000] and not (again / "snapshots" / "step_00003500.msgpack").exists()


def test_replay_buffer_device_mirror_matches_the_host_ring_through_wraparound():
    from orad.data.online_sac import ReplayBuffer

    buffer = ReplayBuffer(10, 2, 1)
    rng = np.random.default_rng(0)
    for added in (3, 4, 6, 12, 1, 9):  # partial syncs, a wrap-around, more than the capacity at once
        for _ in range(added):
            buffer.add(rng.normal(size=2), rng.normal(size=1), rng.normal(), rng.normal(size=2), 0.0)
        device = buffer.device_view()
        for key, host in buffer.arrays.items():
            np.testing.assert_array_equal(np.asarray(getattr(device, key)), host, err_msg=f"{key} after {added}")
    assert buffer.size == 10


def test_medium_is_the_d4rl_level_closest_to_d4rl_replay_size_and_a_miss_is_recorded():
    """Hopper: D4RL's medium data sit at ~44 normalized (raw ~1412), +- 8 points. Snapshots in the band are
    scored closest-to-402k first; the first whose full score stays in the band is kept; when no full score
    is in the band the closest is kept and recorded as missed."""
    from orad.scores import normalized_score
    from orad.envs import get_env
    from orad.zoo.export import choose_medium

    raw = lambda level: -20.272305 + level / 100 * (3234.3 + 20.272305)  # noqa: E731  (D4RL's hopper references)
    snapshots = [{"step": 100_000, "return_mean": raw(45)}, {"step": 300_000, "return_mean": raw(43)},
                 {"step": 390_000, "return_mean": raw(50)}, {"step": 600_000, "return_mean": raw(80)}]
    full = {100_000: raw(44), 300_000: raw(47), 390_000: raw(55)}  # the 390k snapshot falls out on 100 episodes
    chosen, score, record = choose_medium(snapshots, "hopper", lambda s: {"return_mean": full[s["step"]]})
    assert chosen["step"] == 300_000 and record["in_band"]
    assert record["found_normalized"] == pytest.approx(float(normalized_score(get_env("hopper"), raw(47))))
    assert [c["step"] for c in record["candidates"]] == [390_000, 300_000, 100_000]
    _, _, missed = choose_medium(snapshots, "hopper", lambda s: {"return_mean": raw(70)})
    assert not missed["in_band"] and missed["target_normalized"] == 44.0


def test_a_changed_zoo_entry_rebuilds_the_cache_and_a_store_of_the_old_build_takes_no_new_runs(test_zoo, tmp_path,
                                                                                                 monkeypatch):
    from orad.data import registry

    monkeypatch.setenv("ORAD_ZOO", str(test_zoo))
    monkeypatch.setenv("ORAD_HOME", str(tmp_path / "home"))
    assert json.loads((test_zoo / "manifest.json").read_text())["envs"]["hopper"]["zoo_version"] == zoo.EXPORT_VERSION
    logs = []
    path = registry.ensure_built("hopper-medium-replay", logs.append, progress=False)
    assert logs == [f"building dataset hopper-medium-replay into {path} (first use)"]
    assert d4rl.read_metadata(path)["zoo_version"] == zoo.EXPORT_VERSION
    before = zoo.sha256_of(path)
    registry.ensure_built("hopper-medium-replay", logs.append, progress=False)
    assert len(logs) == 1  # the same zoo entry: the cached file is reused
    spec = tmp_path / "spec.toml"
    spec.write_text(SWEEP_SPEC)
    store = tmp_path / "results.sqlite"
    env = {"ORAD_ZOO": str(test_zoo), "ORAD_HOME": str(tmp_path / "home")}
    done = run_cli("sweep", str(spec), "--store", str(store), "--workers", "1", "--quiet", env=env)
    assert done.returncode == 0, done.stderr

    changed = tmp_path / "zoo"  # the same zoo with a shorter replay path: another behaviour, another build
    shutil.copytree(test_zoo, changed)
    manifest = json.loads((changed / "manifest.json").read_text())
    path_entry = manifest["envs"]["hopper"]["replay_path"]
    path_entry["size"] -= path_entry["segments"].pop()["steps"]
    (changed / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("ORAD_ZOO", str(changed))
    registry.ensure_built("hopper-medium-replay", logs.append, progress=False)
    assert "hopper's zoo entry has changed since" in logs[-1]
    assert zoo.sha256_of(path) != before and d4rl.read_metadata(path)["zoo_digest"] == zoo.env_digest("hopper")

    again = run_cli("sweep", str(spec), "--store", str(store), "--workers", "1", "--quiet",
                    env={**env, "ORAD_ZOO": str(changed)})
    assert again.returncode == 2
    assert "holds runs on hopper-medium-replay built from zoo v2" in again.stderr and "Use a new --store" in again.stderr


def test_two_processes_wanting_one_dataset_build_it_once_and_a_sweep_builds_only_for_unfinished_runs(
        test_zoo, tmp_path, monkeypatch):
    from orad.data import registry
    from orad.experiments import runner, spec as spec_module
    from orad.experiments.store import Store

    monkeypatch.setenv("ORAD_ZOO", str(test_zoo))
    monkeypatch.setenv("ORAD_HOME", str(tmp_path / "serial"))
    serial = zoo.sha256_of(registry.ensure_built("hopper-medium-replay", progress=False))
    env = {**os.environ, "ORAD_ZOO": str(test_zoo), "ORAD_HOME": str(tmp_path / "shared")}
    command = [sys.executable, "-m", "orad.cli", "data", "build", "hopper-medium-replay", "--no-progress"]
    both = [subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)]
    outputs = [p.communicate(timeout=300) for p in both]
    assert [p.returncode for p in both] == [0, 0], outputs
    logs = "".join(out + err for out, err in outputs)
    assert logs.count("building dataset hopper-medium-replay into") == 1, logs  # the second waited and read it
    assert logs.count(f"sha256 {serial}") == 2  # both report the one file, the bytes a lone build writes

    sweep = spec_module.parse(SWEEP_SPEC.replace('datasets = ["hopper-medium-replay"]',
                                                 'datasets = ["hopper-medium-replay", "hopper-standin"]'))
    store = Store(tmp_path / "results.sqlite")
    store.add_jobs(sweep.name, list(sweep.jobs))
    assert runner._datasets_with_work(sweep, store) == ["hopper-medium-replay", "hopper-standin"]
    store.finish(next(j.key for j in sweep.jobs if j.dataset == "hopper-medium-replay"), 1.0, 1.0, "run")
    assert runner._datasets_with_work(sweep, store) == ["hopper-standin"]  # a finished run's data is not rebuilt


SWEEP_SPEC = """
name = "zoo-change"
[train]
algos = ["td3bc"]
datasets = ["hopper-medium-replay"]
defenses = ["none"]
seeds = [0]
steps = 100
[eval]
attacks = ["clean"]
episodes = 1
"""
