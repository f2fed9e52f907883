"""Experiment specs: the grid a spec expands to, the presets, and clear errors for malformed specs."""

from __future__ import annotations

import json

import pytest

from orad.errors import ConfigError
from orad.experiments import spec

SMALL = """
name = "t"
[train]
algos = ["td3bc", "cql"]
datasets = ["hopper-medium-replay"]
defenses = ["none", "critic", "actor"]
training_attacks = ["default", "random"]
lambdas = [0.5, 1]
seeds = [0, 1]
steps = 100
[eval]
attacks = ["clean", "random", "critic"]
eps = [0.05, 0.1]
episodes = 3
"""

ROBUST = SMALL.replace('"critic"]\neps', '"robust_critic"]\neps') + "[eval.robust_critic]\n"


def test_a_spec_expands_to_the_full_grid_with_stable_ids():
    parsed = spec.parse(SMALL)
    # per algorithm: none + 2 defenses x 2 attacks x 2 lambdas = 9 variants, x 2 seeds
    assert len(parsed.jobs) == 2 * 9 * 2
    defended = [j for j in parsed.jobs if j.defense == "critic" and j.training_attack == "critic"]
    assert {j.lam for j in defended} == {0.5, 1.0}  # "default" is the critic attack for the critic defense
    undefended = [j for j in parsed.jobs if j.defense == "none"]
    assert all(j.training_attack == "" and j.lam == 0.0 for j in undefended) and len(undefended) == 4
    assert len({j.key for j in parsed.jobs}) == len(parsed.jobs)
    assert [j.key for j in spec.parse(SMALL).jobs] == [j.key for j in parsed.jobs]  # same spec, same ids
    assert parsed.evaluations == (("clean", 0.0), ("random", 0.05), ("random", 0.1), ("critic", 0.05),
                                  ("critic", 0.1))
    # the PGD step scales with the radius unless a spec fixes it (the paper: 0.01 at eps 0.05)
    assert parsed.evaluation.step_size_at(0.05) == pytest.approx(0.01)
    assert parsed.evaluation.step_size_at(0.1) == pytest.approx(0.02)
    fixed = spec.parse(SMALL.replace("episodes = 3", "episodes = 3\nstep_size = 0.01"))
    assert fixed.evaluation.step_size_at(0.1) == 0.01


def test_presets_load_with_the_papers_shape():
    paper = spec.load("paper")
    table1 = [j for j in paper.jobs if j.defense == "none" and j.dataset.startswith("walker2d")]
    assert {j.algo for j in table1} == {"td3bc", "cql", "bcq"}
    defended = [j for j in paper.jobs if j.defense != "none"]
    assert {j.algo for j in defended} == {"td3bc"} and {j.lam for j in defended} == {0.1, 0.5, 1.0, 5.0, 10.0}
    # 3 algos x 3 walker datasets + TD3+BC's 9 datasets x (1 + 2 x 5) variants, minus TD3+BC's 3 shared
    # undefended walker runs, all x 5 seeds
    assert len(paper.jobs) == (9 + 9 * 11 - 3) * 5
    assert all(j.steps == 500_000 for j in paper.jobs)
    assert paper.evaluation.eps == (0.05,) and paper.evaluation.pgd_steps == 5
    for name in ("quick", "smoke"):
        assert spec.load(name).jobs


@pytest.mark.parametrize("text, message", [
    ("name = 1\n[train]\n[eval]", "name must be a non-empty string"),
    ("[train\n", "not valid TOML"),
    ("[eval]\nattacks=['clean']\nepisodes=1", "needs a [train] table"),
    (SMALL.replace('algos = ["td3bc", "cql"]', 'algos = ["td3bc", "dqn"]'), "unknown algo 'dqn'; valid: td3bc, cql, bcq"),
    (SMALL.replace('"random"]\nlambdas', '"robust_critic"]\nlambdas'), "unknown training_attack 'robust_critic'"),
    (SMALL.replace("lambdas = [0.5, 1]", "lambdas = [-1]"), "lambdas must be non-negative"),
    (SMALL.replace("seeds = [0, 1]", "seeds = [0, 0]"), "seeds has repeats"),
    (SMALL.replace("seeds = [0, 1]", 'seeds = ["a"]'), "expected ints"),
    (SMALL.replace("steps = 100", "steps = 0"), "steps must be a positive integer"),
    (SMALL.replace("steps = 100", "steps = 101"), "steps must be a multiple of 2 (td3bc does 2 critic steps"),
    (SMALL.replace("episodes = 3", "episodes = 3\nepisode = 4"), "unknown key(s) in [eval]: episode"),
    (SMALL.replace("steps = 100", "steps = 100\nlr = 1"), "unknown key(s) in [train]: lr"),
    (SMALL.replace('attacks = ["clean", "random", "critic"]', 'attacks = ["fgsm"]'), "unknown attack 'fgsm'"),
    (SMALL.replace("eps = [0.05, 0.1]", "eps = []"), "[eps] must be a non-empty list"),
    (SMALL.replace("episodes = 3", "episodes = 3\nstep_size = 'big'"), "step_size must be a non-negative number"),
    (SMALL.replace("episodes = 3", "episodes = 3\ncurve_every = 1500"), "curve_every must be a multiple of 1000"),
    (SMALL.replace("episodes = 3", "episodes = 3\ncurve_episodes = 0"), "curve_episodes must be a positive"),
    (SMALL + "[eval.robust_critic]\nfit_steps = 100\n", "[eval.robust_critic] is given but no attack"),
    (ROBUST + "fit_step = 100\n", "[eval.robust_critic] has no setting 'fit_step'; valid: action_eps"),
    (ROBUST + "fit_steps = 1.5\n", "[eval.robust_critic] fit_steps must be an integer"),
    (ROBUST + "fit_steps = 0\n", "robust critic: fit_steps must be positive"),
    (ROBUST + "next_action = 'sarsa'\n", "next_action must be buffer or policy"),
])
def test_malformed_specs_are_refused_naming_the_key(text, message):
    with pytest.raises(ConfigError) as err:
        spec.parse(text, "exp.toml")
    assert message in str(err.value) and "exp.toml" in str(err.value)


def test_an_eval_table_sets_q_rs_fit_and_names_it_in_the_protocol():
    from orad.attacks import AUXILIARIES

    q_r = AUXILIARIES["robust_critic"]
    default, short = spec.parse(ROBUST.replace("[eval.robust_critic]\n", "")), spec.parse(ROBUST + "fit_steps = 20000\n")
    assert default.evaluation.auxiliary_config(q_r).fit_steps == 150_000  # the authors' code's fit
    assert short.evaluation.auxiliary_config(q_r).fit_steps == 20_000
    protocols = [json.loads(s.evaluation.protocol("robust_critic", "td3bc")) for s in (default, short)]
    assert protocols[0]["q_r"] != protocols[1]["q_r"]  # another fit: a store evaluates again
    assert [p["q_r_fit"] for p in protocols] == ["150k TD steps on 10k transitions", "20k TD steps on 10k transitions"]
    # the fit in words only describes the key: a stored protocol without it is the same protocol
    without_words = json.dumps({k: v for k, v in protocols[1].items() if k != "q_r_fit"})
    assert spec.canonical_protocol("robust_critic", without_words) == spec.canonical_protocol(
        "robust_critic", json.dumps(protocols[1]))
    # the other attacks' protocols do not depend on Q_R's settings
    assert default.evaluation.protocol("critic") == short.evaluation.protocol("critic")


def test_the_campaign_presets_fit_q_r_as_the_authors_code_and_quick_as_its_committed_store():
    from orad.attacks import AUXILIARIES

    q_r = AUXILIARIES["robust_critic"]
    for name, steps in (("paper", 150_000), ("paper-cpu", 150_000), ("quick", 20_000)):
        config = spec.load(name).evaluation.auxiliary_config(q_r)
        assert (config.fit_steps, config.transitions) == (steps, 10_000), name


def test_unknown_file_names_the_presets(tmp_path):
    with pytest.raises(ConfigError, match="presets: paper, paper-cpu, quick, smoke"):
        spec.load(str(tmp_path / "missing.toml"))
