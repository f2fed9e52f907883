"""Every registered algorithm, with and without each defense: one contract, learning, and the defenses' effect.

The contract runs on tiny networks and random data; learning and sensitivity train on a real Hopper-v5
dataset (D4RL format) with small networks so the whole file stays within a couple of minutes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import orad
from orad import defenses, replay
from orad.algos import ALGORITHMS, get_algorithm
from orad.algos.common import UPDATE_METRICS
from orad.attacks import AttackConfig, AttackModel, make_attack
from orad.data import d4rl
from orad.defenses import DefenseConfig, make_defense
from orad.envs import ENVS
from orad.scores import normalized_score
from orad.training import init_state, make_train_chunk, to_transitions
from conftest import run_cli
from test_evaluate import _random_policy_return
from test_algo_reference import RECORDED_ALGORITHMS

OBS, ACT = 5, 2
TINY = {"td3bc": {}, "cql": {"n_actions": 3}, "bcq": {"n_action_samples": 3, "vae_hidden": (16, 16)},
        "iql": {"reward_scale": 1.0, "actor_decay_steps": 100}}  # IQL's data-dependent fields, resolved by hand


def _config(name: str, hidden=(16, 16), batch_size=8, **extra):
    algo = get_algorithm(name)
    return algo, algo.config_cls(hidden=hidden, batch_size=batch_size, **{**TINY[name], **extra})


def _random_data(n: int = 64) -> replay.Transition:
    keys = jax.random.split(jax.random.key(7), 4)
    return replay.Transition(obs=jax.random.normal(keys[0], (n, OBS)),
                             action=jnp.tanh(jax.random.normal(keys[1], (n, ACT))),
                             reward=jax.random.normal(keys[2], (n,)),
                             next_obs=jax.random.normal(keys[3], (n, OBS)),
                             done=(jnp.arange(n) % 10 == 0).astype(jnp.float32))


def assert_update_contract(algo, config, kind: str, before, after, metrics, n_updates: int, obs_dim: int,
                           act_dim: int) -> None:
    """What every algorithm's `update` must do, checked on `after` = `before` plus `n_updates` updates (`metrics`:
    the last update's): count its steps, report finite metrics with the defense's penalty exactly when defended,
    train every parameter of the acting networks, act in the action bounds with a nonzero gradient, and give
    one Q value per observation."""
    assert int(after.step) == n_updates * algo.steps_per_update(config)
    for key in ("critic_loss", "actor_loss", "q_mean", "defense_penalty"):
        assert np.isfinite(float(metrics[key])), (key, metrics)
    assert set(UPDATE_METRICS) | set(algo.shown_metrics) <= set(metrics), (algo.name, sorted(metrics))
    assert (float(metrics["defense_penalty"]) > 0) == (kind != "none")
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), algo.actor_params(before), algo.actor_params(after))
    assert all(jax.tree.leaves(moved))  # every parameter of the acting networks was trained
    obs = jax.random.normal(jax.random.key(3), (6, obs_dim))
    action = algo.act(config, algo.actor_params(after), obs, jax.random.key(4))
    assert action.shape == (6, act_dim) and float(jnp.abs(action).max()) <= 1.0
    grad = jax.grad(lambda o: algo.deterministic_action(config, algo.actor_params(after), o).sum())(obs)
    assert np.isfinite(np.asarray(grad)).all() and float(jnp.abs(grad).sum()) > 0
    assert algo.q_value(config, algo.critic_params(after), obs, action).shape == (6,)


# The algorithms with recorded numbers meet this contract in test_algo_reference.py, on the very updates whose
# numbers it pins (one compiled program per case instead of two); the others meet it here.
@pytest.mark.parametrize("kind", ["none", "critic", "actor"])
@pytest.mark.parametrize("name", sorted(set(ALGORITHMS) - set(RECORDED_ALGORITHMS)))
def test_update_contract(name, kind):
    algo, config = _config(name)
    defense = make_defense(DefenseConfig(kind=kind, lam=10.0), algo, config)
    state = algo.init(config, jax.random.key(0), OBS, ACT)
    update = jax.jit(lambda s: algo.update(config, s, _random_data(), defense))
    new, metrics = update(state)
    new, metrics = update(new)
    assert_update_contract(algo, config, kind, state, new, metrics, 2, OBS, ACT)


def test_defense_terms_are_the_papers_regularizers():
    """Exact values on a linear critic and actor: lambda * mean_i E[(Q_i(s~,a) - Q_i(s,a))^2] (summed over i
    with critic_reduce="sum") and lambda * E[(pi(s~) - pi(s))^2] (or toward the data action)."""
    w = jnp.array([[1.0, -2.0], [0.5, 3.0]])  # two linear critics Q_i(s, a) = w_i . s
    q_fn = lambda obs, action: (obs @ w.T).T  # noqa: E731  (num=2, B)
    obs = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    perturbed = obs + jnp.array([[0.1, -0.1], [0.0, 0.1], [-0.1, -0.1]])
    action = jnp.zeros((3, 1))
    per_critic = [(((perturbed - obs) @ w[i]) ** 2).mean() for i in range(2)]
    for reduce, expected in (("mean", 2.0 * (per_critic[0] + per_critic[1]) / 2),
                             ("sum", 2.0 * (per_critic[0] + per_critic[1]))):
        defense = defenses.Defense("critic", 2.0, "clean", None, critic_reduce=reduce)
        q, penalty = defenses.critic_terms(defense, q_fn, obs, action, perturbed)
        np.testing.assert_allclose(q, q_fn(obs, action))
        np.testing.assert_allclose(penalty, expected, rtol=1e-6)

    pi_fn = lambda o: jnp.tanh(o[:, :1])  # noqa: E731
    actor_defense = defenses.Defense("actor", 0.5, "clean", None)
    pi, penalty = defenses.actor_terms(actor_defense, pi_fn, obs, perturbed, action + 0.3)
    np.testing.assert_allclose(pi, pi_fn(obs))
    np.testing.assert_allclose(penalty, 0.5 * ((pi_fn(perturbed) - pi_fn(obs)) ** 2).mean(), rtol=1e-6)
    toward_data = defenses.Defense("actor", 0.5, "data", None)
    _, penalty = defenses.actor_terms(toward_data, pi_fn, obs, perturbed, action + 0.3)
    np.testing.assert_allclose(penalty, 0.5 * ((pi_fn(perturbed) - 0.3) ** 2).mean(), rtol=1e-6)
    assert defenses.critic_terms(defenses.NO_DEFENSE, q_fn, obs, action, None)[1] == 0


def test_defense_clean_side_is_a_fixed_target_unless_asked_otherwise():
    """The gradient of lambda E[(Q(s~,a) - Q(s,a))^2] for a linear Q = w . s: with the clean side fixed (the
    authors' code) 2 lambda E[(w.(s~-s)) s~]; with gradients through both sides 2 lambda E[(w.(s~-s)) (s~-s)]."""
    obs = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    perturbed = obs + jnp.array([[0.1, -0.1], [0.0, 0.1], [-0.1, -0.1]])
    action = jnp.zeros((3, 1))
    w = jnp.array([[1.0, -2.0]])
    gap = (perturbed - obs) @ w[0]
    for clean_target, expected in (("fixed", 2 * (gap[:, None] * perturbed).mean(0)),
                                   ("through", 2 * (gap[:, None] * (perturbed - obs)).mean(0))):
        defense = defenses.Defense("critic", 1.0, "clean", None, clean_target=clean_target)
        grad = jax.grad(lambda w: defenses.critic_terms(defense, lambda o, a: (o @ w.T).T, obs, action,
                                                        perturbed)[1])(w)
        np.testing.assert_allclose(grad[0], expected, rtol=1e-5)
    # the actor: pi(s) = v . s; fixed: only pi(s~) is pulled toward pi(s)
    for clean_target, expected in (("fixed", 2 * (gap[:, None] * perturbed).mean(0)),
                                   ("through", 2 * (gap[:, None] * (perturbed - obs)).mean(0))):
        defense = defenses.Defense("actor", 1.0, "clean", None, clean_target=clean_target)
        grad = jax.grad(lambda v: defenses.actor_terms(defense, lambda o: o @ v.T, obs, perturbed, action)[1])(w)
        np.testing.assert_allclose(grad[0], expected, rtol=1e-5)


def test_training_attack_stays_in_the_ball_and_uses_the_current_networks():
    algo, config = _config("td3bc")
    defense = make_defense(DefenseConfig(kind="critic", eps=0.05), algo, config)
    state = algo.init(config, jax.random.key(0), OBS, ACT)
    obs = jax.random.normal(jax.random.key(1), (32, OBS))
    perturbed = defense.perturb(state, obs, jax.random.key(2))
    assert float(jnp.abs(perturbed - obs).max()) <= 0.05 + 1e-6
    critic, actor = algo.critic_params(state), algo.actor_params(state)
    q_clean = algo.q_value(config, critic, obs, algo.deterministic_action(config, actor, obs))
    q_attacked = algo.q_value(config, critic, obs, algo.deterministic_action(config, actor, perturbed))
    assert float(q_attacked.mean()) < float(q_clean.mean())  # the critic attack lowers Q(s, pi(s~))


# ---- on real data ---------------------------------------------------------------------------------------

LEARN = {  # small networks; steps chosen so each run takes seconds here
    "td3bc": dict(hidden=(256, 256), steps=2000),
    "cql": dict(hidden=(64, 64), steps=2000, batch_size=128),
    "bcq": dict(hidden=(64, 64), steps=2000, batch_size=128, vae_hidden=(64, 64)),
    "iql": dict(hidden=(256, 256), steps=2000, batch_size=128),  # at 64-64 its AWR weights are still noise here
}


def _learn_config(name: str):
    settings = dict(LEARN[name])
    steps = settings.pop("steps")
    algo = get_algorithm(name)
    return algo, algo.config_cls(**settings), steps


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_each_algorithm_learns_on_real_data(name, small_dataset_path, tmp_path):
    algo, config, steps = _learn_config(name)
    run = orad.train(orad.TrainConfig(dataset=str(small_dataset_path), algo=name, steps=steps, seeds=(0,),
                                      log_every=500, checkpoint_every=steps, algo_config=config),
                     tmp_path / name, progress=False, log=lambda _: None)
    assert run.updates_per_s > 0 and run.wall_clock_s > 0
    result = orad.evaluate(orad.load_policy(tmp_path / name), episodes=5)
    random_score = normalized_score(ENVS["hopper"], _random_policy_return(5, 12345))
    assert result.normalized.mean() > random_score + 5, (name, result.normalized.mean(), random_score)


def _train_in_memory(algo, config, defense_config, data, lower, upper, updates: int, seed: int = 0):
    defense = make_defense(defense_config, algo, config, lower, upper)
    state = init_state(algo, config, (seed,), OBS_HOPPER, ACT_HOPPER)
    state, _ = make_train_chunk(algo, config, defense)(state, data, updates)
    return jax.tree.map(lambda x: x[0], state)


OBS_HOPPER, ACT_HOPPER = 11, 3
# CQL's losses are on the scale of Q itself (TD3+BC normalizes its actor loss by |Q|; BCQ's VAE loss is O(0.1)),
# so the same lambda regularizes CQL far less: the test uses a lambda of the size CQL needs to show the effect.
DEFENSE_LAM = {"td3bc": 10.0, "cql": 100.0, "bcq": 10.0, "iql": 10.0}
# With the authors' convention (Q(s, a) a fixed target) the critic defense does not lower CQL's or BCQ's critic
# sensitivity in these 800 steps (measured: CQL 0.114 -> 0.100 at lambda 10, and at lambda 100 its Q grows to
# ~390 and the sensitivity to 12.2; BCQ 0.066 -> 0.079 at lambda 10, 0.117 at 30), while with gradients through
# both sides it does (CQL 0.064 averaged over the twins, 0.052 summed; BCQ 0.062 averaged, below 0.06 summed):
# see docs/FIDELITY.md. These two use orad 0.2's conventions (summed, gradients through both sides) here.
LEGACY = {"clean_target": "through", "critic_reduce": "sum"}
DEFENSE_CONVENTIONS = {("cql", "critic"): LEGACY, ("bcq", "critic"): LEGACY}


@pytest.fixture(scope="module")
def sensitivity_setup(small_dataset_path):
    """The small dataset as transitions, and each algorithm's undefended run, trained once for both kinds."""
    dataset = d4rl.read(small_dataset_path)
    mean, std = dataset.observation_stats()
    data = to_transitions(dataset, mean, std)
    plain_runs = {}

    def setup(name: str):
        algo, config, _ = _learn_config(name)
        config = algo.resolved(config, dataset, 800)  # IQL: its reward scale from the data, its actor decay
        updates = 800 // algo.steps_per_update(config)
        if name not in plain_runs:
            plain_runs[name] = _train_in_memory(algo, config, DefenseConfig(), data, None, None, updates)
        return algo, config, data, updates, plain_runs[name]

    return setup


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["critic", "actor"])
@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_defense_lowers_the_sensitivity_it_targets(name, kind, sensitivity_setup):
    """Same data, seed and steps, with and without the defense; sensitivity measured under the same attack
    (the defense's default training attack, run against each trained network)."""
    algo, config, data, updates, plain = sensitivity_setup(name)
    defense_config = DefenseConfig(kind=kind, lam=DEFENSE_LAM[name], **DEFENSE_CONVENTIONS.get((name, kind), {}))
    defended = _train_in_memory(algo, config, defense_config, data, None, None, updates)

    obs, action = data.obs[:1024], data.action[:1024]
    model = AttackModel(actor=lambda p, o: algo.deterministic_action(config, p, o),
                        q=lambda p, o, a: algo.q_value(config, p, o, a))
    attack = jax.jit(make_attack(defense_config.training_attack, model, AttackConfig()))

    def sensitivity(state) -> float:
        params = {"actor": algo.actor_params(state), "critic": algo.critic_params(state)}
        perturbed = attack(params, obs, jax.random.key(11))
        if kind == "critic":
            q = lambda o: algo.q_value(config, params["critic"], o, action)  # noqa: E731
            return float(jnp.abs(q(perturbed) - q(obs)).mean())
        pi = lambda o: algo.deterministic_action(config, params["actor"], o)  # noqa: E731
        return float(jnp.linalg.norm(pi(perturbed) - pi(obs), axis=-1).mean())

    without, with_defense = sensitivity(plain), sensitivity(defended)
    assert with_defense < 0.9 * without, (name, kind, without, with_defense)  # measured here: 0.4-0.8x


@pytest.mark.slow
def test_cli_trains_a_defended_cql_run_and_records_its_cost(small_dataset_path, tmp_path):
    out = tmp_path / "cql-ad"
    args = ["train", "--dataset", str(small_dataset_path), "--algo", "cql", "--hidden", "32,32", "--n-actions", "3",
            "--defense", "actor", "--lam", "2", "--defense-attack", "random", "--steps", "200", "--log-every", "100",
            "--out", str(out), "--json", "--no-progress"]
    done = run_cli(*args)
    assert done.returncode == 0, done.stderr
    import json

    summary = json.loads(done.stdout)
    assert summary["algo"] == "cql" and summary["defense"]["kind"] == "actor" and summary["defense"]["lam"] == 2
    assert summary["updates_per_s"] > 0 and summary["wall_clock_s"] > 0
    assert summary["final_metrics"][0]["defense_penalty"] > 0
    run = json.loads((out / "run.json").read_text())
    assert run["identity"]["train"]["defense"]["attack"] == "random"  # the defense is part of the run identity
    policy = orad.load_policy(out)
    assert policy.algo.name == "cql"
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [100, 200] and all(r["steps_per_s"] > 0 for r in rows)


@pytest.mark.slow
def test_divergence_stops_with_a_clear_message(small_dataset_path, tmp_path):
    out = tmp_path / "diverging"
    args = ["train", "--dataset", str(small_dataset_path), "--algo", "cql", "--hidden", "32,32", "--n-actions", "3",
            "--critic-lr", "100", "--steps", "1000", "--log-every", "100", "--out", str(out), "--no-progress"]
    done = run_cli(*args)
    assert done.returncode == 2
    assert "orad: error: training diverged: critic_loss" in done.stderr and "Traceback" not in done.stderr
    assert "no checkpoint had been written yet" in done.stderr
    assert not (out / "policy.msgpack").exists() and not (out / "result.json").exists()


def test_iql_value_regression_is_an_expectile():
    """IQL's L2_tau has its minimum at the tau-expectile (found here by bisection on its defining equation
    tau E[(u - v)+] = (1 - tau) E[(v - u)+]); tau = 0.5 gives the mean."""
    from orad.algos import iql

    u = np.random.default_rng(0).standard_normal(4001) ** 3  # skewed, so expectiles differ from the mean
    for tau in (0.5, 0.7, 0.9):
        lo, hi = u.min(), u.max()
        for _ in range(100):
            v = (lo + hi) / 2
            lo, hi = (v, hi) if tau * np.maximum(u - v, 0).mean() > (1 - tau) * np.maximum(v - u, 0).mean() else (lo, v)
        grad = jax.grad(lambda c: iql.expectile_loss(jnp.asarray(u) - c, tau))(jnp.asarray(v))
        assert abs(float(grad)) < 1e-4, (tau, float(grad))
        if tau == 0.5:
            assert abs(v - u.mean()) < 1e-6
