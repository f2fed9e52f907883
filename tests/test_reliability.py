"""Reliability: SIGKILL at named points of real work (fault injection), then the same command again; bad-input
fuzzing with hypothesis (specs, CLI options, dataset files); artifacts that cannot run code or escape the cache.

Counts of every case here are in docs/RELIABILITY.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import signal
import sqlite3
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import h5py
import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import orad
from conftest import ROOT, run_cli, short_run_command
from orad import checkpoint, cli
from orad.attacks import AUXILIARIES
from orad.errors import OradError
from orad.experiments import spec as spec_module
from orad.robust_critic import RobustCriticConfig
from orad.rundir import RunDir

KILLED = -signal.SIGKILL


def _killed_at(point: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    done = run_cli(*args, env={"ORAD_KILL_AT": point}, timeout=timeout)
    assert done.returncode == KILLED, f"not killed at {point}: rc {done.returncode}\n{done.stderr}"
    return done


# ---- faults: SIGKILL at a named point, then the same command ------------------------------------------------


def test_a_build_killed_before_its_rename_leaves_nothing_and_the_rerun_gives_the_same_bytes(tmp_path):
    out = tmp_path / "hopper-medium.hdf5"
    build = ("data", "build", "hopper-medium", "--transitions", "2000", "--out", str(out), "--no-progress")
    _killed_at("fileio.before_rename", *build)
    assert not out.exists()  # only an orphaned temporary, which is never read as the dataset
    assert len(list(tmp_path.glob(".hopper-medium.hdf5.tmp-*"))) == 1
    assert _main(build)[0] == 0
    assert not list(tmp_path.glob(".*.tmp-*"))  # the orphan of the killed build was cleaned up
    reference = tmp_path / "reference.hdf5"
    assert _main(["data", "build", "hopper-medium", "--transitions", "2000", "--out", str(reference),
                  "--no-progress"])[0] == 0
    assert out.read_bytes() == reference.read_bytes()


def test_training_killed_while_writing_a_checkpoint_resumes_to_the_uninterrupted_result(
        small_dataset_path, short_run, tmp_path):
    """The run of the `short_run` fixture, through the CLI, killed just before the rename of its second
    checkpoint (run.json and config.toml are the first two atomic writes): it resumes from the first and ends
    bit for bit equal."""
    out = tmp_path / "killed"
    command = short_run_command(small_dataset_path, out)
    _killed_at("fileio.before_rename:4", *command)
    assert not (out / "policy.msgpack").exists()
    code, err = _main(command)
    assert code == 0 and "from step 200/400" in err, err
    rows = sorted((r["step"], r["seed"]) for r in RunDir.at(out).read_metrics())
    assert rows == [(s, seed) for s in range(100, 401, 100) for seed in (0, 1)]  # each exactly once
    a, b = orad.load_policy(out), orad.load_policy(short_run)
    for x, y in zip(jax.tree.leaves(a.actor_params), jax.tree.leaves(b.actor_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_training_killed_while_writing_its_run_json_starts_again_when_run_again(small_dataset_path, tmp_path):
    """Killed inside the very first write (run.json, before its rename): the directory holds only that write's
    temporary file, which must not make the rerun refuse the directory as "not an orad run" (a sweep hit this)."""
    out = tmp_path / "killed"
    command = ("train", "--dataset", str(small_dataset_path), "--steps", "100", "--log-every", "50", "--out", str(out))
    _killed_at("fileio.before_rename:1", *command)
    assert [f.name.split("-")[0] for f in out.iterdir()] == [".run.json.tmp"]
    code, err = _main(command)
    assert code == 0, err
    assert (out / "policy.msgpack").is_file() and not list(out.glob(".*.tmp-*"))


def test_an_attack_killed_mid_episode_completes_when_run_again(trained_run, tmp_path):
    run = tmp_path / "run"
    subprocess.run(["cp", "-r", str(trained_run), str(run)], check=True)
    for made_by_other_tests in ("attacks", "robust_critic"):  # reports and Q_R caches of test_attacks
        subprocess.run(["rm", "-rf", str(run / made_by_other_tests)], check=True)
    attack = ("attack", str(run), "--attacks", "clean,critic", "--episodes", "2", "--json", "--quiet")
    _killed_at("evaluation.step:40", *attack)
    assert not (run / "attacks").exists()  # no partial report
    code, err = _main(attack)
    assert code == 0 and len(json.loads(_main.out)["results"]) == 2, err


def test_a_q_r_fit_killed_between_its_chunks_or_its_cache_files_resumes_to_the_uninterrupted_fit(trained_run, tmp_path):
    """The default fit of 150k TD steps takes ~35 min on one core: killed after its 4th of 10 chunks, the same
    command resumes from the saved state; killed again between its two cache files, the half-written cache is
    not taken for a fitted Q_R and only the last chunk runs again. The Q_R it caches is byte for byte the
    uninterrupted fit's, and a second call reads it from the cache."""
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    for run in (killed, whole):
        subprocess.run(["cp", "-r", str(trained_run), str(run)], check=True)
        subprocess.run(["rm", "-rf", str(run / "attacks"), str(run / "robust_critic")], check=True)

    def robust(run):
        return ("attack", str(run), "--attacks", "robust_critic", "--episodes", "1", "--rc-transitions", "400",
                "--rc-episodes", "2", "--rc-fit-steps", "100", "--json")

    _killed_at("robust_critic.after_chunk:4", *robust(killed))
    examination, partial = sorted((killed / "robust_critic").iterdir())
    assert partial.name.endswith(".partial.msgpack") and examination.name.endswith(".examination.msgpack")
    saved_examination = examination.read_bytes()
    damaged = tmp_path / "damaged"  # the same state with one byte flipped: refused, and the fit starts again
    subprocess.run(["cp", "-r", str(killed), str(damaged)], check=True)
    flipped = bytearray((damaged / "robust_critic" / partial.name).read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF
    (damaged / "robust_critic" / partial.name).write_bytes(bytes(flipped))
    again = _killed_at("robust_critic.between_files", *robust(killed))
    assert "resuming the fit from 40/100 TD steps" in again.stderr, again.stderr
    # on the examination it was made on, read back, not made again (another machine might make another one)
    assert "examination is read from" in again.stderr and "examining the policy" not in again.stderr
    assert "50/100 TD steps" in again.stderr and "30/100 TD steps" not in again.stderr  # only the chunks left
    code, err = _main(robust(killed))
    assert code == 0 and "resuming the fit from 90/100 TD steps" in err, err
    resumed = json.loads(_main.out)["results"]
    assert _main(robust(killed))[0] == 0 and json.loads(_main.out)["results"] == resumed  # from the cache
    assert _main(robust(whole))[0] == 0
    assert json.loads(_main.out)["results"] == resumed
    (cache,) = (killed / "robust_critic").glob("*.msgpack")  # the partial file and the examination are gone
    assert cache.read_bytes() == (whole / "robust_critic" / cache.name).read_bytes()
    assert cache.with_suffix(".json").read_text() == (whole / "robust_critic" / cache.with_suffix(".json").name).read_text()
    code, err = _main(robust(damaged))
    assert code == 0 and "cannot be resumed" in err and "fitting from the start" in err and "10/100 TD steps" in err, err
    # an examination that names another policy (a run directory trained again) is not used: examined anew
    foreign = tmp_path / "foreign" / "robust_critic"
    subprocess.run(["cp", "-r", str(whole), str(foreign.parent)], check=True)
    subprocess.run(["rm", "-rf", str(foreign), str(foreign.parent / "attacks")], check=True)
    foreign.mkdir()
    checkpoint.save(foreign / examination.name, checkpoint._restore(saved_examination, "saved")["state"],
                    {"policy": "another policy"})
    code, err = _main(robust(foreign.parent))
    assert code == 0 and "is not used (it is of another policy)" in err and "examining the policy" in err, err
    assert json.loads(_main.out)["results"] == resumed
    assert json.loads(_main.out)["results"] == resumed
    assert (damaged / "robust_critic" / cache.name).read_bytes() == cache.read_bytes()


def test_a_diverging_run_stops_with_its_last_good_checkpoint_kept_then_resumes_from_it(
        small_dataset_path, tmp_path, monkeypatch):
    out = tmp_path / "run"
    command = ["train", "--dataset", str(small_dataset_path), "--steps", "1000", "--log-every", "250",
               "--checkpoint-every", "500", "--out", str(out), "--no-progress"]
    monkeypatch.setenv("ORAD_NAN_AT_STEP", "750")
    code, err = _main(command)
    assert code == 2 and "training diverged: critic_loss = nan for seed 0 by step 750" in err, err
    assert "the last good checkpoint (step 500) is kept" in err
    assert not (out / "policy.msgpack").exists() and not (out / "result.json").exists()
    monkeypatch.delenv("ORAD_NAN_AT_STEP")
    code, err = _main(command)
    assert code == 0 and "from step 500/1000" in err, err


WRITER = textwrap.dedent("""
    import sys
    from orad.experiments.spec import TrainJob
    from orad.experiments.store import Store
    store = Store(sys.argv[1])
    jobs = [TrainJob("td3bc", "hopper-medium", "none", "", 0.0, seed, 100) for seed in range(8)]
    store.add_jobs("t", jobs)
    for job in jobs:
        for eps in (0.05, 0.1):
            if not store.has_eval(job.key, "random", eps):
                store.record_eval(job.key, "random", eps, 2, 10.0 * job.seed, [job.seed, job.seed], 0.1)
""")


def test_a_store_killed_inside_a_write_transaction_keeps_every_committed_row_and_no_partial_one(tmp_path):
    store = tmp_path / "results.sqlite"
    for point in ("store.before_commit:1", "store.before_commit:6"):
        done = subprocess.run([sys.executable, "-c", WRITER, str(store)], capture_output=True, text=True,
                              env={**_env(), "ORAD_KILL_AT": point}, timeout=120)
        assert done.returncode == KILLED, done.stderr
        with sqlite3.connect(store) as db:
            assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            assert db.execute("SELECT COUNT(*) FROM runs").fetchone()[0] in (0, 8)  # all jobs or none
    with sqlite3.connect(store) as db:  # transactions 1 (jobs) + 2..5 (evals) committed before the 6th died
        assert db.execute("SELECT COUNT(*) FROM evals").fetchone()[0] == 4
    assert subprocess.run([sys.executable, "-c", WRITER, str(store)], env=_env(), timeout=120).returncode == 0
    with sqlite3.connect(store) as db:
        rows = db.execute("SELECT run_key, eps, normalized_mean, return_mean FROM evals").fetchall()
    assert len(rows) == len({(k, e) for k, e, _, _ in rows}) == 16  # every evaluation exactly once
    assert all(r == 10.0 * n for _, _, n, r in rows)


def _env() -> dict:
    import os

    return {k: v for k, v in os.environ.items() if k != "ORAD_KILL_AT"}


# ---- bad input: hypothesis fuzzing --------------------------------------------------------------------------

SCALARS = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                    st.text(max_size=12), st.sampled_from(["td3bc", "cql", "none", "critic", "actor", "default",
                                                           "clean", "random", "eps/steps", "hopper-medium"]))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=3))
TRAIN_KEYS = sorted(spec_module.TRAIN_KEYS) + ["lr"]
EVAL_KEYS = sorted(spec_module.EVAL_KEYS) + ["episode"]


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):  # an inline table, e.g. [eval]'s robust_critic = {fit_steps = 100}
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def _toml(train: dict, evaluation: dict) -> str:
    lines = ['name = "fuzz"', "[train]"] + [f"{k} = {_toml_value(v)}" for k, v in train.items()]
    return "\n".join(lines + ["[eval]"] + [f"{k} = {_toml_value(v)}" for k, v in evaluation.items()]) + "\n"


VALID_TRAIN = {"algos": ["td3bc"], "datasets": ["hopper-medium"], "defenses": ["none", "actor"],
               "training_attacks": ["default"], "lambdas": [1.0], "seeds": [0], "steps": 100}
VALID_EVAL = {"attacks": ["clean", "random", "robust_critic"], "eps": [0.05], "episodes": 1}
Q_R_KEYS = [f.name for f in dataclasses.fields(RobustCriticConfig)] + ["fit_step"]
EVAL_VALUES = st.one_of(VALUES, st.dictionaries(st.sampled_from(Q_R_KEYS), VALUES, max_size=4))


@settings(max_examples=300, deadline=None)
@given(train=st.dictionaries(st.sampled_from(TRAIN_KEYS), VALUES, max_size=8),
       evaluation=st.dictionaries(st.sampled_from(EVAL_KEYS), EVAL_VALUES, max_size=6),
       base=st.booleans())
def test_fuzzed_specs_parse_or_fail_with_one_clear_error(train, evaluation, base):
    if base:  # mutate a valid spec, so that deep checks are reached, not only the first key
        train, evaluation = {**VALID_TRAIN, **train}, {**VALID_EVAL, **evaluation}
    try:
        parsed = spec_module.parse(_toml(train, evaluation), "fuzz.toml")
    except OradError as err:
        assert str(err).startswith("fuzz.toml: ")
        return
    for job in parsed.jobs:  # what was accepted is sound
        assert job.steps > 0 and job.steps % 2 == 0 and job.seed >= 0 and job.lam >= 0 and math.isfinite(job.lam)
    assert parsed.evaluation.episodes > 0
    assert all(math.isfinite(e) and e >= 0 for _, e in parsed.evaluations)
    q_r = parsed.evaluation.auxiliary_config(AUXILIARIES["robust_critic"])  # Q_R's settings: sound too
    assert q_r.fit_steps > 0 and q_r.fit_steps % 10 == 0 and math.isfinite(q_r.lr) and q_r.lr > 0


@settings(max_examples=100, deadline=None)
@given(text=st.text(max_size=200))
def test_fuzzed_spec_text_parses_or_fails_cleanly(text):
    try:
        spec_module.parse(text, "fuzz.toml")
    except OradError:
        pass


BAD_TRAIN_OPTIONS = [
    ("--steps", ["0", "-5", "abc", "1.5", "1e9x", "3"]),
    ("--seeds", ["a", "-1", "0,0", "", "1,,2"]),
    ("--checkpoint-every", ["0", "-1", "333", "x"]),
    ("--log-every", ["0", "-2", "7"]),
    ("--eval-every", ["-1", "x", "300"]),
    ("--eval-episodes", ["-1", "x"]),
    ("--algo", ["dqn", "", "sac"]),
    ("--defense", ["both", "Critic"]),
    ("--defense-attack", ["fgsm", "robust_critic"]),
    ("--lam", ["-1", "nan", "inf", "x"]),
    ("--defense-eps", ["-0.1", "nan", "inf"]),
    ("--defense-steps", ["-1", "x"]),
    ("--batch-size", ["0", "-3", "x"]),
    ("--discount", ["1.5", "-0.1", "nan"]),
    ("--tau", ["2", "inf"]),
    ("--actor-lr", ["-1", "nan", "x"]),
    ("--alpha", ["-2.5", "inf"]),
    ("--env", ["pong", "../hopper"]),
]
GOOD_TRAIN_OPTIONS = [("--steps", "2000"), ("--seeds", "0,1"), ("--log-every", "1000"), ("--batch-size", "64"),
                      ("--eval-every", "0"), ("--defense", "actor --lam 0.5 --defense-eps 0.05")]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(bad=st.sampled_from([(flag, v) for flag, values in BAD_TRAIN_OPTIONS for v in values]),
       good=st.lists(st.sampled_from(GOOD_TRAIN_OPTIONS), max_size=4, unique_by=lambda o: o[0]))
def test_fuzzed_train_options_exit_2_naming_the_bad_option(bad, good, tmp_path):
    """One bad option among good ones: exit 2 with a message naming that option, before any data is read (the
    dataset does not exist, so an accepted bad value would surface as a dataset error instead)."""
    flag, value = bad
    argv = ["train", "--dataset", str(tmp_path / "missing.hdf5"), "--out", str(tmp_path / "run")]
    defense_flags = {"--defense", "--lam", "--defense-eps", "--defense-attack", "--defense-steps"}
    for option, setting in good:
        if option != flag and not (option == "--defense" and flag in defense_flags):
            argv += [option, *setting.split()]
    argv += [f"{flag}={value}"]
    code, err = _main(argv)
    assert code == 2, (argv, err)
    assert "Traceback" not in err and "missing.hdf5" not in err, (argv, err)
    named = flag.lstrip("-").split("-")[-1] in err or flag in err or f"'{value}'" in err or value in err
    assert named, (argv, err)


def _main(argv: list[str]) -> tuple[int, str]:
    """`orad ARGV` in this process (JAX already loaded: fast): (exit status, stderr); stdout in _main.out."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = cli.main(list(argv))
        except SystemExit as exit_:  # argparse's own errors
            code = exit_.code
    _main.out = out.getvalue()
    return code, err.getvalue()


ARRAYS = {"observations": (11,), "actions": (3,), "rewards": (), "terminals": (), "timeouts": ()}


def _valid_arrays(n: int = 50) -> dict:
    rng = np.random.default_rng(0)
    arrays = {k: rng.normal(size=(n, *shape)).astype(np.float32) for k, shape in ARRAYS.items()}
    arrays["terminals"] = np.zeros(n, bool)
    arrays["timeouts"] = np.zeros(n, bool)
    arrays["timeouts"][-1] = True
    return arrays


FAULTS = ["random_bytes", "truncated", "wrong_shape", "wrong_dtype", "huge_claim", "nan", "missing_key", "empty"]


def _damage(arrays: dict, fault: str, key: str, data) -> dict:
    arrays = dict(arrays)
    if fault == "wrong_shape":
        arrays[key] = np.zeros(data.draw(st.sampled_from([(7,), (50, 2, 2), (49, 11), (50, 5), ()])), np.float32)
    elif fault == "wrong_dtype":
        arrays[key] = np.array([data.draw(st.sampled_from([b"a", b"bb"]))] * 50)
    elif fault == "nan":
        values = np.array(arrays[key], np.float32)
        values.reshape(-1)[data.draw(st.integers(0, values.size - 1))] = data.draw(
            st.sampled_from([np.nan, np.inf, -np.inf]))
        arrays[key] = values
    elif fault == "missing_key":
        arrays.pop(key)
    elif fault == "empty":
        arrays = {k: v[:0] for k, v in arrays.items()}
    return arrays


def _write(path: Path, arrays: dict, fmt: str, huge: str | None = None) -> None:
    if fmt == "hdf5":
        with h5py.File(path, "w") as f:
            for k, v in arrays.items():
                if k == huge:  # a header claiming 10^11 rows, with no data behind it
                    f.create_dataset(k, shape=(10**11, *v.shape[1:]), dtype=v.dtype, chunks=(1000, *v.shape[1:]))
                else:
                    f.create_dataset(k, data=v)
    else:
        with zipfile.ZipFile(path, "w") as archive:
            for k, v in arrays.items():
                buffer = io.BytesIO()
                if k == huge:
                    header = {"descr": np.lib.format.dtype_to_descr(v.dtype), "fortran_order": False,
                              "shape": (10**11, *v.shape[1:])}
                    np.lib.format.write_array_header_1_0(buffer, header)
                    buffer.write(v.tobytes())
                else:
                    np.lib.format.write_array(buffer, v, allow_pickle=False)
                archive.writestr(f"{k}.npy", buffer.getvalue())


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fault=st.sampled_from(FAULTS), fmt=st.sampled_from(["hdf5", "npz"]), key=st.sampled_from(list(ARRAYS)),
       data=st.data())
def test_fuzzed_dataset_files_are_refused_with_a_clear_error(fault, fmt, key, data, tmp_path):
    path = tmp_path / f"fuzz.{fmt}"
    if fault == "random_bytes":
        path.write_bytes(data.draw(st.binary(max_size=2000)))
    elif fault == "truncated":
        _write(path, _valid_arrays(), fmt)
        whole = path.read_bytes()
        path.write_bytes(whole[:data.draw(st.integers(0, len(whole) - 1))])
    else:
        _write(path, _damage(_valid_arrays(), fault, key, data), fmt, huge=key if fault == "huge_claim" else None)
    with pytest.raises(OradError) as err:
        orad.load_dataset(str(path), "hopper")
    assert str(path) in str(err.value)


def test_the_cli_refuses_damaged_files_with_exit_2_and_no_traceback(tmp_path):
    cases = 0
    for fmt in ("hdf5", "npz"):
        for huge in ARRAYS:
            path = tmp_path / f"{huge}.{fmt}"
            _write(path, _valid_arrays(), fmt, huge=huge)
            for command in (["data", "validate", str(path)], ["data", "info", str(path)]):
                code, err = _main(command)
                assert code == 2 and "claim" in err and "Traceback" not in err, (command, err)
                cases += 1
    assert cases == 20


# ---- safe artifacts -------------------------------------------------------------------------------------------


def test_no_module_can_load_pickle_or_run_code_from_a_file():
    """Every loader is msgpack (flax), HDF5, npz with allow_pickle=False, JSON, TOML or SQLite."""
    import re

    forbidden = [r"\bimport pickle", r"pickle\.load", r"allow_pickle=True", r"torch\.load", r"yaml\.load\(",
                 r"(?<![\w.])eval\(", r"(?<![\w.])exec\(", r"\bmarshal\b", r"\bshelve\b", r"cloudpickle",
                 r"\bdill\b", r"__import__"]
    sources = list((ROOT / "src" / "orad").rglob("*.py"))
    assert len(sources) > 30
    for source in sources:
        text = source.read_text()
        for pattern in forbidden:
            assert not re.search(pattern, text), f"{source}: {pattern}"
    assert re.search(r"(?<![\w.])eval\(", "x = eval(text)") and not re.search(r"(?<![\w.])eval\(", "cmd_eval(a)")


def test_a_pickled_object_array_is_refused_not_unpickled(tmp_path):
    arrays = _valid_arrays()
    arrays["observations"] = np.array([object()] * 50, dtype=object)
    path = tmp_path / "pickled.npz"
    np.savez(path, **arrays)  # numpy pickles object arrays into the file
    with pytest.raises(OradError, match="dtype object"):
        orad.load_dataset(str(path), "hopper")


@pytest.mark.parametrize("name", ["../../etc/passwd", "hopper-medium/../../x", "/etc/passwd", "..", "hopper-medium\0"])
def test_dataset_names_cannot_escape_the_cache(name, tmp_path):
    code, err = _main(["data", "build", name])
    assert code == 2 and ("unknown dataset" in err or "invalid dataset name" in err), err
    assert "Traceback" not in err
