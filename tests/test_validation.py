"""Bad input: broken dataset files and bad options each give one clear message and exit status 2."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from conftest import run_cli
from orad import cli


def _good_arrays(n=50, obs_dim=11, act_dim=3):
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[-1] = True
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
    }


def _write_h5(path, arrays):
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f[key] = value
    return path


def _broken(kind: str, arrays: dict) -> dict:
    arrays = dict(arrays)
    if kind == "missing key":
        del arrays["actions"]
    elif kind == "wrong rows":
        arrays["rewards"] = arrays["rewards"][:-3]
    elif kind == "wrong ndim":
        arrays["observations"] = arrays["observations"][:, :, None]
    elif kind == "string dtype":
        arrays["actions"] = np.array([["a"] * 3] * len(arrays["rewards"]), dtype="S1")
    elif kind == "nan":
        arrays["observations"] = arrays["observations"].copy()
        arrays["observations"][7, 2] = np.nan
    elif kind == "inf":
        arrays["rewards"] = arrays["rewards"].copy()
        arrays["rewards"][3] = np.inf
    elif kind == "empty":
        arrays = {k: v[:0] for k, v in arrays.items()}
    elif kind == "flags not 0/1":
        arrays["terminals"] = np.full(len(arrays["rewards"]), 2, np.int64)
    elif kind == "next obs size":
        arrays["next_observations"] = arrays["next_observations"][:, :5]
    return arrays


BROKEN = {
    "missing key": "missing key(s) actions",
    "wrong rows": "rows but 'rewards' has",
    "wrong ndim": "'observations' has shape",
    "string dtype": "'actions' has dtype",
    "nan": "NaN or infinite values (first at row 7)",
    "inf": "'rewards' holds 1 NaN or infinite",
    "empty": "empty",
    "flags not 0/1": "'terminals' must hold only 0/1",
    "next obs size": "'next_observations' has 5 columns",
}


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_broken_hdf5_is_refused_with_a_clear_message(kind, tmp_path, capsys):
    path = _write_h5(tmp_path / "hopper_bad.hdf5", _broken(kind, _good_arrays()))
    assert cli.main(["data", "validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("orad: error: ") and str(path) in err and BROKEN[kind] in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("kind", ["missing key", "nan", "empty"])
def test_broken_npz_is_refused(kind, tmp_path, capsys):
    path = tmp_path / "hopper_bad.npz"
    np.savez(path, **_broken(kind, _good_arrays()))
    assert cli.main(["data", "info", str(path)]) == 2
    assert BROKEN[kind] in capsys.readouterr().err


def test_truncated_and_non_hdf5_files(tmp_path, small_dataset_path, capsys):
    truncated = tmp_path / "hopper_truncated.hdf5"
    truncated.write_bytes(small_dataset_path.read_bytes()[: small_dataset_path.stat().st_size // 3])
    text = tmp_path / "hopper_text.hdf5"
    text.write_text("not a dataset\n")
    pickled = tmp_path / "hopper.npz"
    pickled.write_bytes(b"\x80\x04K\x01.")  # a pickle stream: must be refused, never unpickled
    for path in (truncated, text, pickled, tmp_path / "missing.hdf5"):
        assert cli.main(["data", "validate", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"orad: error: {path}"), err


def test_sizes_that_do_not_match_the_environment(tmp_path, capsys):
    path = _write_h5(tmp_path / "data.hdf5", _good_arrays(obs_dim=11, act_dim=3))
    assert cli.main(["data", "validate", str(path), "--env", "walker2d"]) == 2
    assert "do not match Walker2d-v5 (observations 17, actions 6)" in capsys.readouterr().err
    assert cli.main(["data", "validate", str(path), "--env", "ant"]) == 2
    assert "unknown environment 'ant'; valid environments: halfcheetah, hopper, walker2d" in capsys.readouterr().err


def test_validate_reports_checks_and_warnings_as_json(tmp_path, capsys):
    arrays = _good_arrays()
    arrays["actions"] = arrays["actions"] * 3
    path = _write_h5(tmp_path / "hopper_wide.hdf5", arrays)
    assert cli.main(["data", "validate", str(path), "--json"]) == 0
    import json

    report = json.loads(capsys.readouterr().out)
    assert report["valid"] and report["env"] == "hopper"
    assert any("outside the action bound" in w for w in report["warnings"])


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--steps", "0", "--out", "X"], "--steps must be a positive integer (got 0)"),
        (["train", "--steps", "-10", "--out", "X"], "--steps must be a positive integer (got -10)"),
        (["train", "--steps", "1001", "--out", "X"], "--steps must be a multiple of 2"),
        (["train", "--algo", "sac9", "--out", "X"], "unknown algorithm 'sac9'; valid algorithms: bcq, cql, iql, td3bc"),
        (["train", "--phi", "0.1", "--out", "X"], "--phi not an option of td3bc"),
        (["train", "--defense", "critc", "--out", "X"], "unknown defense 'critc'; valid defenses: none, critic, actor"),
        (["train", "--defense", "critic", "--defense-attack", "robust_critic", "--out", "X"],
         "cannot train a defense (it needs rollouts in the test environment)"),
        (["train", "--defense", "actor", "--lam", "-1", "--out", "X"], "--lam must be a non-negative number"),
        (["train", "--defense", "actor", "--defense-eps", "-0.1", "--out", "X"], "--defense-eps must be a non-negative number"),
        (["train", "--algo", "cql", "--n-actions", "0", "--out", "X"], "--n-actions must be a positive integer"),
        (["train", "--env", "pong", "--steps", "10", "--out", "X"], "unknown environment 'pong'"),
        (["train", "--dataset", "nope", "--steps", "10", "--out", "X"], "named datasets: hopper-standin"),
        (["train", "--seeds", "1,1", "--out", "X"], "--seeds has repeats"),
        (["train", "--batch-size", "-1", "--out", "X"], "--batch-size must be a positive integer (got -1)"),
        (["train", "--checkpoint-every", "300", "--log-every", "200", "--out", "X"], "must be a multiple of --log-every"),
        (["eval", "no/such/run"], "no such run directory"),
    ],
)
def test_bad_options_exit_2_with_the_option_named(args, message, tmp_path, capsys):
    args = [str(tmp_path / a) if a == "X" else a for a in args]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert message in err, err


def test_cli_subprocess_prints_no_traceback(tmp_path):
    bad = tmp_path / "hopper_bad.hdf5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 100)  # an HDF5 signature with nothing behind it
    result = run_cli("data", "info", str(bad))
    assert result.returncode == 2
    assert result.stderr.startswith("orad: error:") and "Traceback" not in result.stderr, result.stderr
    result = run_cli("train", "--steps", "abc", "--out", str(tmp_path / "r"))
    assert result.returncode == 2 and "invalid int value: 'abc'" in result.stderr
