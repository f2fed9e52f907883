"""The registries' contracts, for every registered algorithm and attack (what makes a fifth one safe to add),
and the real `orad train` / `orad attack` commands over all of them on small runs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from orad import cli, report
from orad.algos import ALGORITHMS
from orad.algos.common import Algorithm
from orad.attacks import ATTACKS, AUXILIARIES, REGISTRY, TRAINING_ATTACKS, Attack
from orad.defenses import DEFENSES, DefenseConfig


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_algorithm_meets_the_registry_contract(name):
    algo = ALGORITHMS[name]
    assert isinstance(algo, Algorithm) and algo.name == name and algo.title and algo.summary
    assert report.TITLES[name] == algo.title  # tables print the registry's title
    config = algo.config_cls()
    assert dataclasses.is_dataclass(config) and config.validate() is config
    for field in dataclasses.fields(config):  # every hyperparameter teaches its flag
        assert field.metadata.get("help"), (name, field.name)
    with pytest.raises(Exception):
        dataclasses.replace(config, batch_size=0).validate()
    # its update's contract (its metrics among them): test_algorithms.test_update_contract and test_algo_reference
    assert algo.actor_divergence == ("gaussian_kl" if algo.action_distribution else "squared_distance")


@pytest.mark.parametrize("name", ATTACKS)
def test_every_attack_meets_the_registry_contract(name):
    attack = REGISTRY[name]
    assert isinstance(attack, Attack) and attack.name == name and attack.summary
    assert (name in TRAINING_ATTACKS) == (attack.trains_defense and attack.auxiliary is None)
    if attack.auxiliary is not None:
        assert AUXILIARIES[attack.auxiliary.name] is attack.auxiliary
    for defense in DEFENSES[1:]:  # a defense refuses an attack that cannot train it, with the reason
        config = DefenseConfig(kind=defense, attack=name)
        if name in TRAINING_ATTACKS:
            assert config.validate() is config
        else:
            with pytest.raises(Exception, match="cannot train a defense"):
                config.validate()


def test_two_algorithms_may_own_fields_of_the_same_name():
    """Flags are namespaced by algorithm: IQL's and CQL's `temperature`-like fields, and every shared name
    (`tau`, `discount`, ...), reach only the algorithm chosen with --algo."""
    parser = cli.build_parser()
    args = parser.parse_args(["train", "--dataset", "x.hdf5", "--out", "r", "--algo", "iql", "--iql-beta", "5", "--tau", "0.01"])
    config = cli._algorithm_config_from_args(ALGORITHMS["iql"], args)
    assert (config.beta, config.tau) == (5.0, 0.01)
    args = parser.parse_args(["train", "--dataset", "x.hdf5", "--out", "r", "--algo", "cql", "--iql-beta", "5"])
    with pytest.raises(Exception, match="--iql-beta is an option of iql, not of cql"):
        cli._algorithm_config_from_args(ALGORITHMS["cql"], args)


# ---- the real commands, every algorithm x every attack ---------------------------------------------------

SMALL = ["--hidden", "32,32", "--batch-size", "64", "--steps", "200", "--log-every", "100", "--no-progress", "--json"]
SMALL_FLAGS = {"cql": ["--n-actions", "3"], "bcq": ["--n-action-samples", "3", "--vae-hidden", "32,32"]}


@pytest.fixture(scope="module")
def algorithm_runs(small_dataset_path, tmp_path_factory):
    """`orad train` of each algorithm (IQL with each defense), 200 steps of small networks."""
    root = tmp_path_factory.mktemp("algorithm_runs")
    runs = {}
    plan = [(name, "none") for name in sorted(ALGORITHMS)] + [("iql", "critic"), ("iql", "actor")]
    for name, defense in plan:
        out = root / f"{name}-{defense}"
        args = ["train", "--dataset", str(small_dataset_path), "--algo", name, "--defense", defense, "--out",
                str(out), *SMALL, *SMALL_FLAGS.get(name, [])]
        assert cli.main(args) == 0, (name, defense)
        runs[name, defense] = out
    return runs


def test_orad_train_runs_iql_with_each_defense(algorithm_runs):
    for defense in DEFENSES:
        run = algorithm_runs["iql", defense]
        train = json.loads((run / "run.json").read_text())["identity"]["train"]
        assert train["algo"] == "iql" and train["defense"]["kind"] == defense
        config = train["algo_config"]
        assert config["actor_decay_steps"] == 200 and config["reward_scale"] > 0  # resolved, and recorded
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        penalties = [r["defense_penalty"] for r in rows]
        assert all(np.isfinite(p) for p in penalties) and (max(penalties) > 0) == (defense != "none")


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_orad_attack_runs_every_attack_on_every_algorithm(algorithm_runs, name, capsys):
    args = ["attack", str(algorithm_runs[name, "none"]), "--attacks", "all", "--eps", "0.05", "--episodes", "1",
            "--rc-transitions", "300", "--rc-episodes", "2", "--rc-fit-steps", "50", "--json", "--quiet"]
    assert cli.main(args) == 0
    results = json.loads(capsys.readouterr().out)["results"]
    assert [r["attack"] for r in results] == ["clean", *ATTACKS]
    for r in results:
        assert np.isfinite(r["normalized_mean"]), r
        assert r["max_perturbation"] <= r["eps"] + 1e-5, r
