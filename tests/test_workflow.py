"""The researcher's workflow around a run: live tracking (TensorBoard, W&B offline, CSV), config files (TOML and
YAML, round trip, bad input) and policies exported for other libraries (ONNX checked against onnxruntime and
loaded back into `orad attack --policy`; npz applied with numpy alone)."""

from __future__ import annotations

import csv
import glob
import json
import shutil
import struct
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import run_cli
from orad import cli

pytestmark = pytest.mark.slow


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _expected(run: Path, seed: int) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] that the trackers must show for one seed, from metrics.jsonl."""
    from orad.tracking import training_scalars

    out: dict[str, list] = {}
    for row in _metrics(run):
        if row["seed"] == seed:
            for tag, value in training_scalars(row).items():
                out.setdefault(tag, []).append((row["step"], value))
    return out


def _tensorboard(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Scalars as tensorboard's own reader sees them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    reader = EventAccumulator(str(folder))
    reader.Reload()
    return {tag: [(e.step, e.value) for e in reader.Scalars(tag)] for tag in reader.Tags()["scalars"]}


def _csv(folder: Path) -> dict[str, list[tuple[int, float]]]:
    out = {}
    for path in sorted(folder.rglob("*.csv")):
        rows = list(csv.reader(path.read_text().splitlines()))
        assert [int(r[0]) for r in rows] == list(range(1, len(rows) + 1))  # d3rlpy's epoch column: 1, 2, ...
        out[path.relative_to(folder).with_suffix("").as_posix()] = [(int(r[1]), float(r[2])) for r in rows]
    return out


def _wandb_records(run_file: Path):
    """The protobuf records of an offline W&B run file (LevelDB log format: 7-byte file header, 32 KiB blocks,
    each record crc32, length, type (1 full, 2 first, 3 middle, 4 last), data)."""
    from wandb.proto import wandb_internal_pb2

    data = run_file.read_bytes()
    assert data[:4] == b":W&B"
    pos, parts = 7, []
    while pos + 7 <= len(data):
        if 32768 - pos % 32768 < 7:  # a block's tail too short for a header is padding
            pos += 32768 - pos % 32768
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        parts.append(data[pos + 7:pos + 7 + length])
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(b"".join(parts))
            parts = []
            yield record


def _wandb_runs(run: Path) -> dict[str, dict]:
    """W&B run id -> {"group": ..., "history": {tag: [(step, value)]}} of a run directory's offline runs."""
    runs = {}
    for path in glob.glob(str(run / "wandb" / "offline-run-*" / "*.wandb")):
        for record in _wandb_records(Path(path)):
            kind = record.WhichOneof("record_type")
            if kind == "run":
                entry = runs.setdefault(record.run.run_id, {"history": {}})
                entry["group"] = record.run.run_group
            elif kind == "history":
                items = {(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in record.history.item}
                entry = runs.setdefault(Path(path).stem[len("run-"):], {"history": {}})
                for tag, value in items.items():
                    if "/" in tag:
                        entry["history"].setdefault(tag, []).append((items["step"], value))
    return runs


def _main(capsys, *args: str) -> tuple[int, str, str]:
    code = cli.main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ---- tracking ---------------------------------------------------------------------------------------------

def test_tensorboard_and_csv_show_the_metrics_and_scores_a_resumed_run_logs_each_step_once(
        small_dataset_path, tmp_path):
    run = tmp_path / "run"
    args = ("train", "--dataset", str(small_dataset_path), "--steps", "600", "--seeds", "0,1", "--log-every", "100",
            "--checkpoint-every", "200", "--eval-every", "300", "--eval-episodes", "1", "--out", str(run),
            "--log", "tensorboard,csv", "--no-progress")
    # Killed just before the 4th atomic rename (run.json, config.toml, checkpoint@200, checkpoint@400): the
    # trackers have seen steps 300 and 400, the run restarts from step 200.
    killed = run_cli(*args, env={"ORAD_KILL_AT": "fileio.before_rename:4"})
    assert killed.returncode == -9, killed.stderr
    from orad import checkpoint

    # the step-200 checkpoint, moved aside as the previous one just before the killed write of the next
    assert checkpoint.read_meta(run / "checkpoint.prev.msgpack")["step"] == 200
    assert not (run / "checkpoint.msgpack").exists()
    assert max(int(r[1]) for r in csv.reader((run / "csv/seed_0/train/q_mean.csv").read_text().splitlines())) >= 300
    done = run_cli(*args)
    assert done.returncode == 0 and "resuming" in done.stderr, done.stderr

    for seed in (0, 1):
        expected = _expected(run, seed)
        assert {"train/critic_loss", "train/q_mean", "train/actor_loss", "train/defense_penalty",
                "train/steps_per_s", "curve/return", "curve/normalized"} <= set(expected)
        assert [s for s, _ in expected["train/q_mean"]] == [100, 200, 300, 400, 500, 600]
        assert [s for s, _ in expected["curve/normalized"]] == [300, 600]
        for shown in (_tensorboard(run / "tensorboard" / f"seed_{seed}"), _csv(run / "csv" / f"seed_{seed}")):
            assert set(shown) == set(expected)
            for tag, points in expected.items():
                assert [s for s, _ in shown[tag]] == [s for s, _ in points], tag  # each step once, in order
                np.testing.assert_allclose([v for _, v in shown[tag]], [v for _, v in points], rtol=1e-6)

    # An evaluation and an attack report of the finished run go to the same streams, at its final step.
    evaluated = run_cli("eval", str(run), "--episodes", "1", "--log", "tensorboard,csv", "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    per_seed = json.loads(evaluated.stdout)["per_seed"]
    attacked = run_cli("attack", str(run), "--attacks", "random", "--eps", "0.05", "--episodes", "1",
                       "--log", "csv", "--json", "--quiet")
    assert attacked.returncode == 0, attacked.stderr
    random = [r for r in json.loads(attacked.stdout)["results"] if r["attack"] == "random"][0]["per_seed"]
    for seed, clean, noisy in zip((0, 1), per_seed, random):
        board = _tensorboard(run / "tensorboard" / f"seed_{seed}")
        assert board["eval/clean/normalized"] == [(600, pytest.approx(clean["normalized_mean"], rel=1e-6))]
        table = _csv(run / "csv" / f"seed_{seed}")
        assert table["eval/clean/return"] == [(600, pytest.approx(clean["return_mean"], rel=1e-9))]
        assert table["eval/random@0.05/normalized"] == [(600, pytest.approx(noisy["normalized_mean"], rel=1e-9))]


def test_wandb_offline_runs_hold_the_same_scalars_one_run_per_seed(small_dataset_path, tmp_path):
    run = tmp_path / "wb"
    done = run_cli("train", "--dataset", str(small_dataset_path), "--steps", "300", "--seeds", "0,1",
                   "--log-every", "100", "--out", str(run), "--log", "wandb", "--no-progress",
                   env={"WANDB_MODE": "offline", "WANDB_SILENT": "true"})
    assert done.returncode == 0, done.stderr
    runs = _wandb_runs(run)
    assert len(runs) == 2 and all(entry["group"] == "wb" for entry in runs.values())  # group: the run's name
    for seed in (0, 1):
        (history,) = [e["history"] for key, e in runs.items() if key.endswith(f"-s{seed}")]
        expected = _expected(run, seed)
        assert set(history) == set(expected)
        for tag, points in expected.items():
            assert history[tag] == [(s, pytest.approx(v, rel=1e-6)) for s, v in points], tag


def test_a_missing_tracker_package_names_the_extra_to_install(tmp_path, small_dataset_path):
    blocker = tmp_path / "blocked"
    blocker.mkdir()
    (blocker / "tensorboardX.py").write_text("raise ImportError('tensorboardX is not installed here')\n")
    result = run_cli("train", "--dataset", str(small_dataset_path), "--steps", "100", "--out", str(tmp_path / "r"),
                     "--log", "tensorboard", env={"PYTHONPATH": str(blocker)})
    assert result.returncode == 2
    assert "orad: error: --log tensorboard needs the tensorboardX package: pip install 'orad[tensorboard]'" \
        in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "r").exists()  # refused before anything was written


def test_wandb_without_an_account_or_offline_mode_says_what_to_do(tmp_path, small_dataset_path):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update(HOME=str(tmp_path), WANDB_CONFIG_DIR=str(tmp_path / "cfg"))  # no login anywhere
    result = subprocess.run([sys.executable, "-m", "orad.cli", "train", "--dataset", str(small_dataset_path),
                             "--steps", "100", "--out", str(tmp_path / "r"), "--log", "wandb"],
                            capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "orad: error: --log wandb:" in result.stderr and "WANDB_MODE=offline" in result.stderr


# ---- config files -----------------------------------------------------------------------------------------

CONFIG = """\
dataset = "{dataset}"
algo = "td3bc"
steps = 20
seeds = [0, 1]
log_every = 10

[defense]
kind = "actor"
lam = 0.5
steps = 2

[td3bc]
alpha = 3.0
"""


def _identity(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())["identity"]


def test_a_config_file_trains_a_run_whose_written_config_trains_the_same_run(small_dataset_path, tmp_path, capsys):
    import yaml

    first = tmp_path / "first.toml"
    first.write_text(CONFIG.format(dataset=small_dataset_path))
    code, _, err = _main(capsys, "train", "--config", str(first), "--out", str(tmp_path / "a"), "--no-progress")
    assert code == 0, err
    identity = _identity(tmp_path / "a")
    assert identity["train"]["defense"]["lam"] == 0.5 and identity["train"]["algo_config"]["alpha"] == 3.0
    assert identity["train"]["seeds"] == [0, 1] and identity["train"]["steps"] == 20

    written = tmp_path / "a" / "config.toml"
    code, _, err = _main(capsys, "train", "--config", str(written), "--out", str(tmp_path / "b"), "--no-progress")
    assert code == 0, err
    assert _identity(tmp_path / "b") == identity
    assert (tmp_path / "b" / "config.toml").read_text() == written.read_text()

    # YAML in, YAML out, the same run; a flag on the command line overrides the file.
    as_yaml = tmp_path / "same.yaml"
    import tomllib

    as_yaml.write_text(yaml.safe_dump(tomllib.loads(written.read_text())))
    code, _, err = _main(capsys, "train", "--config", str(as_yaml), "--out", str(tmp_path / "c"), "--no-progress")
    assert code == 0, err
    assert _identity(tmp_path / "c") == identity and (tmp_path / "c" / "config.yaml").is_file()
    assert not (tmp_path / "c" / "config.toml").exists()
    code, _, err = _main(capsys, "train", "--config", str(as_yaml), "--out", str(tmp_path / "d"), "--steps", "10",
                         "--lam", "2", "--alpha", "2.5", "--seed", "3", "--no-progress")
    assert code == 0, err
    overridden = _identity(tmp_path / "d")["train"]
    assert (overridden["steps"], overridden["defense"]["lam"], overridden["algo_config"]["alpha"],
            overridden["seeds"]) == (10, 2.0, 2.5, [3])
    assert overridden["defense"]["steps"] == 2  # what the flags did not name still comes from the file


@pytest.mark.parametrize("body, message", [
    ("stepz = 10", "unknown key 'stepz'"),
    ("steps = 'ten'", "steps must be an integer (got 'ten')"),
    ("steps = 1.5", "steps must be an integer"),
    ("seeds = [0, 'a']", "seeds must be a non-empty list of integers"),
    ("seed = 1\nseeds = [2]", "give seed or seeds, not both"),
    ("[defense]\nlamda = 1.0", "[defense] has no setting 'lamda'"),
    ("[defense]\nlam = 'big'", "[defense] lam must be a number (got 'big')"),
    ("[cql]\ncql_alpha = 5.0", "[cql] holds cql's hyperparameters, but algo is 'td3bc'"),
    ("[td3bc]\nalpha = true", "[td3bc] alpha must be a number (got True)"),
    ("log = ['tensorbord']", "log: unknown tracker 'tensorbord'"),
    ("steps = = 3", "not valid TOML"),
    ("defense = 3", "[defense] must be a table of settings"),
])
def test_a_bad_config_file_is_an_error_naming_the_file_and_the_key(body, message, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(f'dataset = "hopper-standin"\n{body}\n')
    code, _, err = _main(capsys, "train", "--config", str(path), "--out", str(tmp_path / "r"))
    assert code == 2 and err.startswith(f"orad: error: --config {path}: ") and message in err, err
    assert not (tmp_path / "r").exists()


def test_config_files_that_cannot_be_read_and_a_missing_out_are_clear_errors(tmp_path, capsys):
    (tmp_path / "c.json").write_text("{}")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    (tmp_path / "ok.toml").write_text('dataset = "hopper-standin"\n')
    for args, message in (
        (("--config", str(tmp_path / "none.toml"), "--out", "x"), "none.toml: no such file"),
        (("--config", str(tmp_path / "c.json"), "--out", "x"), "expected a .toml, .yaml or .yml file"),
        (("--config", str(tmp_path / "list.yaml"), "--out", "x"), "expected a table of settings"),
        (("--config", str(tmp_path / "ok.toml")), "--out RUN_DIR is required"),
    ):
        code, _, err = _main(capsys, "train", *args)
        assert code == 2 and message in err and err.startswith("orad: error:"), err


def test_the_shipped_configs_are_the_paper_presets_runs_and_load_by_name(capsys):
    from orad import config_file
    from orad.experiments import spec as spec_module

    shipped = {p.relative_to(config_file.PRESETS).as_posix(): p.read_text()
               for p in config_file.PRESETS.glob("*/*.toml")}
    assert shipped == config_file.paper_presets()  # regenerated, not edited: `python -m orad.config_file`
    assert len(shipped) == 33  # TD3+BC x {none, critic, actor} x 9 datasets; CQL and BCQ x 3 walker2d datasets
    paper = spec_module.load("paper")
    for name in shipped:
        options = config_file.train_options(name[:-len(".toml")])  # by name, as --config takes it
        job = next(j for j in paper.jobs if j.algo == options["algo"] and j.dataset == options["dataset"]
                   and j.defense == options["defense_kind"] and j.seed == 0 and j.lam in (0.0, 1.0))
        assert options["steps"] == job.steps == 500_000 and options["seeds"] == (0, 1, 2, 3, 4), name
        assert options.get("defense_lam", 1.0) == 1.0 and options["eval_every"] == 50_000


# ---- export -----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def four_runs(trained_run, small_dataset_path, tmp_path_factory) -> dict[str, Path]:
    """TD3+BC (the shared 2000-step run, copied: default-size networks), CQL, BCQ and IQL trained briefly on the
    small dataset; CQL's and BCQ's with small networks (the exporter reads the layers' shapes; at default size
    their training is most of this fixture's time)."""
    import orad
    from orad.algos import get_algorithm

    small = {"cql": dict(hidden=(32, 32), batch_size=64, n_actions=3),
             "bcq": dict(hidden=(32, 32), batch_size=64, n_action_samples=3, vae_hidden=(32, 32))}
    root = tmp_path_factory.mktemp("export")
    runs = {"td3bc": root / "td3bc"}
    shutil.copytree(trained_run, runs["td3bc"])
    for algo in ("cql", "bcq", "iql"):
        runs[algo] = root / algo
        config = get_algorithm(algo).config_cls(**small[algo]) if algo in small else None
        orad.train(orad.TrainConfig(dataset=str(small_dataset_path), algo=algo, steps=100, log_every=100,
                                    checkpoint_every=100, algo_config=config), runs[algo], progress=False,
                   log=lambda _: None)
    return runs


@pytest.mark.parametrize("algo", ["td3bc", "cql", "bcq", "iql"])
def test_an_exported_onnx_policy_and_critic_equal_orads_under_onnxruntime(algo, four_runs, small_dataset_path, capsys):
    import onnx
    import onnxruntime

    import orad
    from orad.data import load_dataset

    run = four_runs[algo]
    code, out, err = _main(capsys, "export", str(run), "--format", "onnx", "--critic", "--json")
    assert code == 0, err
    files = json.loads(out)["files"]
    policy = orad.load_policy(run)
    observations = load_dataset(str(small_dataset_path))[0].observations[:1000].astype(np.float32)
    params = jax.tree.map(lambda x: x[0], policy.actor_params)
    normalized = policy.normalize(observations)
    if algo == "bcq":  # its file holds latents drawn once from the seed: orad's own function of the same draws
        ours = policy.algo.frozen_act(policy.algo_config, jax.random.key(policy.seeds[0]), 3)(params, normalized)
    else:
        ours = policy.act(observations)
    actions = onnxruntime.InferenceSession(files["policy"]).run(None, {"observation": observations})[0]
    assert actions.shape == (1000, 3) and np.abs(actions).max() > 1e-3
    np.testing.assert_allclose(actions, np.asarray(ours), atol=1e-5, rtol=0)

    q = onnxruntime.InferenceSession(files["critic"]).run(None, {"observation": observations, "action": actions})[0]
    reference = policy.q_value(jax.tree.map(lambda x: x[0], policy.critic_params), normalized, actions)
    np.testing.assert_allclose(q, np.asarray(reference), rtol=1e-5, atol=1e-5)
    meta = {p.key: p.value for p in onnx.load(files["policy"]).metadata_props}
    assert meta["algo"] == algo and meta["env"] == "Hopper-v5"
    assert meta["latents"].startswith("frozen") == (algo == "bcq")


def test_an_exported_policy_loads_back_into_orad_attack_with_the_same_clean_score(four_runs, tmp_path, capsys):
    run = four_runs["td3bc"]
    code, out, err = _main(capsys, "export", str(run), "--critic", "--seed", "1", "--out", str(tmp_path / "onnx"),
                           "--json")
    assert code == 0, err
    files = json.loads(out)["files"]
    code, attacked_out, err = _main(capsys, "attack", "--policy", files["policy"], "--critic", files["critic"],
                                    "--env", "hopper", "--obs-stats", files["obs_stats"], "--attacks",
                                    "clean,critic,actor", "--eps", "0.05", "--episodes", "2", "--out",
                                    str(tmp_path / "attacked"), "--json", "--quiet")
    assert code == 0, err
    code, own, err = _main(capsys, "eval", str(run), "--episodes", "2", "--json")
    assert code == 0, err
    clean = [r for r in json.loads(attacked_out)["results"] if r["attack"] == "clean"][0]
    seed_1 = json.loads(own)["per_seed"][1]
    assert clean["return_mean"] == pytest.approx(seed_1["return_mean"], rel=1e-4)  # the same policy, seed 1's
    attacked = {r["attack"] for r in json.loads(attacked_out)["results"]}
    assert attacked == {"clean", "critic", "actor"}


def test_an_npz_export_is_plain_arrays_a_numpy_forward_pass_reproduces(four_runs, small_dataset_path, tmp_path,
                                                                        capsys):
    import orad
    from orad.data import load_dataset
    from orad.export import read_npz

    run = four_runs["td3bc"]
    code, _, err = _main(capsys, "export", str(run), "--format", "npz", "--out", str(tmp_path), "--json")
    assert code == 0, err
    meta, arrays = read_npz(tmp_path / "policy.npz")
    assert meta["algo"] == "td3bc" and meta["seeds"] == [0, 1] and meta["format_version"] == 1
    with np.load(tmp_path / "policy.npz", allow_pickle=False) as raw:  # numpy alone reads it
        assert set(raw.files) == {"meta", *arrays}
    observations = load_dataset(str(small_dataset_path))[0].observations[:500]
    policy = orad.load_policy(run)
    for seed_index in (0, 1):
        x = (observations - arrays["obs_mean"]) / arrays["obs_std"]
        for layer in range(3):
            x = x @ arrays[f"actor/MLP_0/Dense_{layer}/kernel"][seed_index] + arrays[f"actor/MLP_0/Dense_{layer}/bias"][seed_index]
            x = np.maximum(x, 0) if layer < 2 else meta["algo_config"]["max_action"] * np.tanh(x)
        np.testing.assert_allclose(x, policy.act(observations, seed_index=seed_index), atol=1e-5)


def test_export_refuses_what_it_cannot_do(four_runs, tmp_path, capsys):
    for args, message in (
        ((str(tmp_path / "missing"),), "no such run directory"),
        ((str(four_runs["td3bc"]), "--seed", "7"), "--seed 7: the run has seeds [0, 1]"),
        ((str(four_runs["td3bc"]), "--format", "npz", "--critic"), "--critic and --seed apply to --format onnx"),
    ):
        code, _, err = _main(capsys, "export", *args)
        assert code == 2 and message in err and err.startswith("orad: error:"), err
