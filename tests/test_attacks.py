"""Attacks: the eps-ball bound (property-based), PGD against an analytic worst case, and on a trained run."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import orad
from orad import cli
from orad.attacks import ATTACKS, AttackConfig, AttackModel, make_attack
from orad.data import d4rl
from orad.nets import CriticEnsemble, DeterministicActor
from orad.robust_critic import (FIT_CHUNKS, RobustCriticConfig, chunk_step_keys, collect, fit, fit_chunk, fit_inputs,
                                robust_q)

OBS, ACT = 4, 2
_ACTOR = DeterministicActor((8,), ACT)
_CRITIC = CriticEnsemble((8,), num=1)


def _random_model_and_params(seed: int):
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    obs, act = jnp.zeros((1, OBS)), jnp.zeros((1, ACT))
    params = {"actor": _ACTOR.init(k1, obs)["params"], "critic": _CRITIC.init(k2, obs, act)["params"],
              "robust_critic": _CRITIC.init(k3, obs, act)["params"]}
    q = lambda p, s, a: _CRITIC.apply({"params": p}, s, a)[0]  # noqa: E731
    model = AttackModel(actor=lambda p, s: _ACTOR.apply({"params": p}, s), q=q, robust_q=q)
    return model, params


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 1000),
    eps=st.floats(0.0, 0.5),
    steps=st.integers(0, 6),
    step_size=st.floats(0.0, 0.3),
    bounded=st.booleans(),
    name=st.sampled_from(ATTACKS),
)
def test_every_attack_stays_inside_the_ball_and_the_bounds(seed, eps, steps, step_size, bounded, name):
    model, params = _random_model_and_params(seed)
    obs = jax.random.normal(jax.random.key(seed + 1), (16, OBS)) * 2.0
    lower, upper = (jnp.full(OBS, -1.0), jnp.full(OBS, 1.5)) if bounded else (None, None)
    config = AttackConfig(eps=eps, steps=steps, step_size=step_size)
    attack = make_attack(name, model, config, lower, upper)
    perturbed = attack(params, obs, jax.random.key(seed + 2))
    assert float(jnp.abs(perturbed - obs).max()) <= eps + 1e-6
    if bounded:  # inside the range, except where the clean observation itself lies outside it
        assert bool(jnp.all((perturbed >= jnp.minimum(lower, obs) - 1e-6) & (perturbed <= jnp.maximum(upper, obs) + 1e-6)))


def test_pgd_critic_attack_reaches_the_analytic_worst_corner():
    """Linear actor pi(s) = s A and linear critic Q(s, a) = a.w: min over the ball of w.(s~ A) is at
    s - eps * sign(A w), a corner of the box; sign-gradient PGD must land exactly there."""
    rng = np.random.default_rng(0)
    a_matrix, w = jnp.asarray(rng.normal(size=(OBS, ACT))), jnp.asarray(rng.normal(size=ACT))
    model = AttackModel(actor=lambda p, s: s @ p, q=lambda p, s, a: a @ p)
    obs = jnp.asarray(rng.normal(size=(32, OBS)))
    config = AttackConfig(eps=0.05, steps=12, step_size=0.01)  # 12 steps of 0.01 cross the whole ball
    attack = make_attack("critic", model, config)
    perturbed = attack({"actor": a_matrix, "critic": w}, obs, jax.random.key(0))
    corner = obs - 0.05 * jnp.sign(a_matrix @ w)
    np.testing.assert_allclose(perturbed, corner, atol=1e-6)
    # With bounds the worst point is the corner clipped into the box.
    upper = obs.max(axis=0) - 0.01
    bounded = make_attack("critic", model, config, None, upper)({"actor": a_matrix, "critic": w}, obs,
                                                                jax.random.key(0))
    np.testing.assert_allclose(bounded, jnp.minimum(corner, jnp.maximum(upper, obs)), atol=1e-6)


def test_actor_attack_with_sigma_inverse_weights_dimensions():
    model = AttackModel(actor=lambda p, s: s[:, :ACT], q=lambda p, s, a: a.sum(-1))
    obs = jnp.zeros((3, OBS))
    config = AttackConfig(eps=0.1, steps=20, step_size=0.02)
    perturbed = make_attack("actor", model, config, sigma_inv=jnp.diag(jnp.array([100.0, 0.01])))(
        {"actor": None}, obs, jax.random.key(1))
    assert np.allclose(np.abs(perturbed[:, 0]), 0.1, atol=1e-6)  # the heavily weighted dimension goes to the edge


@pytest.mark.slow
def test_on_a_trained_run_critic_and_actor_attacks_beat_random(trained_run, small_dataset_path):
    policy = orad.load_policy(trained_run)
    dataset = d4rl.read(small_dataset_path)
    obs = jnp.asarray(policy.normalize(dataset.observations[::20][:256]))
    params = {"actor": jax.tree.map(lambda p: p[0], policy.actor_params),
              "critic": jax.tree.map(lambda p: p[0], policy.critic_params)}
    model = AttackModel(actor=policy.deterministic_action, q=policy.q_value)
    config = AttackConfig()  # the paper's eps 0.05, 5 steps of 0.01
    perturbed = {name: make_attack(name, model, config)(params, obs, jax.random.key(0))
                 for name in ("random", "critic", "actor")}
    q_after = {n: float(policy.q_value(params["critic"], obs, policy.deterministic_action(params["actor"], x)).mean())
               for n, x in perturbed.items()}
    assert q_after["critic"] < q_after["random"], q_after
    clean_action = policy.deterministic_action(params["actor"], obs)
    moved = {n: float(jnp.linalg.norm(policy.deterministic_action(params["actor"], x) - clean_action, axis=-1).mean())
             for n, x in perturbed.items()}
    assert moved["actor"] > moved["random"], moved


@pytest.fixture(scope="module")
def examined(trained_run):
    """The trained run's policy examined for 2000 transitions per seed, and Q_R fitted on that buffer with the
    default smoothness weight (shared: collecting and fitting are the slow parts)."""
    policy = orad.load_policy(trained_run)
    config = RobustCriticConfig(transitions=2000, episodes=4, fit_steps=1500)
    buffers = collect(policy, config, seed=0)
    return policy, config, buffers, fit(policy, buffers, config, seed=0)


@pytest.mark.slow
def test_robust_critic_td_error_falls_during_its_fit(examined):
    # The relative TD error (squared TD error / squared target) is the fit's measure: the absolute one first
    # grows while the values rise from 0 to their scale (~100 here with gamma 0.99).
    policy, config, buffers, fitted = examined
    assert buffers.obs.shape == (2, 2000, 11)
    # SARSA's a': the action of the same slot's next step (rows are time-major: t * slots + slot)
    has_next = np.asarray(buffers.has_next_action[0], bool)
    rows = np.nonzero(has_next[:-config.episodes])[0]
    assert len(rows) > 1500 and not has_next[np.asarray(buffers.done[0]) > 0].any()
    np.testing.assert_array_equal(np.asarray(buffers.next_action[0])[rows],
                                  np.asarray(buffers.action[0])[rows + config.episodes])
    np.testing.assert_allclose(np.asarray(buffers.next_obs[0])[rows], np.asarray(buffers.obs[0])[rows + config.episodes],
                               atol=1e-5)
    params, td_errors, relative, _ = fitted
    assert td_errors.shape == relative.shape == (2, 10)
    assert (relative[:, -1] < 0.2 * relative[:, 0]).all(), relative
    q = robust_q(config)(jax.tree.map(lambda p: p[0], params), buffers.obs[0][:5], buffers.action[0][:5])
    assert q.shape == (5,) and bool(jnp.isfinite(q).all())


def _worst_action_gap(q, params, obs, action, eps: float, key, starts: int = 16, steps: int = 20) -> float:
    """An independent, stronger search than the fit's inner max: many random starts in B(a, eps) ∩ [-1, 1],
    each climbed by 20 small sign-gradient steps; the largest (Q(s, a^) - Q(s, a))^2 per row, averaged.
    The starts climb as one compiled program (eagerly, each step's gradient was traced anew)."""
    lo, hi = jnp.maximum(action - eps, -1.0), jnp.minimum(action + eps, 1.0)
    q_clean = q(params, obs, action)
    gap = lambda a: (q(params, obs, a) - q_clean) ** 2  # noqa: E731

    def climb(k):
        step = lambda _, a: jnp.clip(a + (eps / 8) * jnp.sign(jax.grad(lambda x: gap(x).sum())(a)), lo, hi)  # noqa: E731
        return gap(jax.lax.fori_loop(0, steps, step, jax.random.uniform(k, action.shape, minval=lo, maxval=hi)))

    return float(jax.jit(jax.vmap(climb))(jax.random.split(key, starts)).max(axis=0).mean())


@pytest.mark.slow
def test_robust_critic_smoothness_term_is_active_and_smooths_q_r(examined):
    """The action-smoothness term of L_R is > 0 while fitting, and Q_R fitted with it has a smaller worst
    action gap than Q_R fitted on the same buffer without it (orad <= 0.2 started the inner max at a^ = a,
    where the gradient is 0: the term was identically 0 and both fits were the same)."""
    policy, config, buffers, smoothed = examined
    assert (smoothed.smoothness > 0).all(), smoothed.smoothness
    q = robust_q(config)
    obs, action = buffers.obs[0][:512], buffers.action[0][:512]
    gaps = {"smoothed": _worst_action_gap(q, jax.tree.map(lambda p: p[0], smoothed.params), obs, action,
                                          config.action_eps, jax.random.key(7)),
            "plain": _worst_action_gap(q, _seed0_fit(policy, buffers, dataclasses.replace(config, smoothing=0.0)),
                                       obs, action, config.action_eps, jax.random.key(7))}
    assert gaps["smoothed"] < 0.8 * gaps["plain"], gaps


def _seed0_fit(policy, buffers, config):
    """Seed 0's Q_R params of `fit(policy, buffers, config, seed=0)` with only seed 0 fitted: the same start,
    the same batches (fit's key for each chunk, seed 0's row), half the work of fitting both seeds."""
    state, transitions, next_actions = fit_inputs(policy, buffers, config, seed=0)
    first = lambda tree: jax.tree.map(lambda x: x[:1], tree)  # noqa: E731
    state, transitions, next_actions = first(state), first(transitions), next_actions[:1]
    chunk, n_seeds, per_chunk = fit_chunk(config), len(policy.seeds), config.fit_steps // FIT_CHUNKS
    for c in range(FIT_CHUNKS):
        state, _ = chunk(state, transitions, next_actions, chunk_step_keys(0, c, n_seeds, per_chunk)[:1])
    return jax.tree.map(lambda p: p[0], state[0])


@pytest.mark.slow
def test_attacked_evaluation_is_reproducible_and_checks_the_bound(trained_run):
    policy = orad.load_policy(trained_run)
    config = AttackConfig(eps=0.2)
    first = orad.evaluate(policy, episodes=2, attack="critic", attack_config=config, max_steps=200)
    second = orad.evaluate(policy, episodes=2, attack="critic", attack_config=config, max_steps=200)
    np.testing.assert_array_equal(first.returns, second.returns)
    assert 0.0 < first.max_perturbation <= 0.2 + 1e-5
    noisy = [orad.evaluate(policy, episodes=2, attack="random", attack_config=config, attack_seed=s, max_steps=200)
             for s in (0, 0, 1)]
    np.testing.assert_array_equal(noisy[0].returns, noisy[1].returns)
    assert not np.array_equal(noisy[0].returns, noisy[2].returns)


@pytest.mark.slow
def test_attack_cli_table_json_and_bad_input(trained_run, capsys):
    args = ["attack", str(trained_run), "--attacks", "clean,random,actor", "--eps", "0.05,0.1", "--episodes", "2",
            "--json", "--quiet"]
    assert cli.main(args) == 0
    import json

    report = json.loads(capsys.readouterr().out)
    keys = [(r["attack"], r["eps"]) for r in report["results"]]
    assert keys == [("clean", 0.0), ("random", 0.05), ("actor", 0.05), ("random", 0.1), ("actor", 0.1)]
    for r in report["results"]:
        assert r["max_perturbation"] <= r["eps"] + 1e-5
    assert {r.get("divergence") for r in report["results"] if r["attack"] == "actor"} == {"squared_distance"}
    robust = ["attack", str(trained_run), "--attacks", "robust_critic", "--eps", "0.05", "--episodes", "1",
              "--rc-transitions", "400", "--rc-episodes", "2", "--rc-fit-steps", "200", "--json", "--quiet"]
    assert cli.main(robust) == 0
    fit_report = json.loads(capsys.readouterr().out)["robust_critic_fit"]
    assert [row["seed"] for row in fit_report["per_seed"]] == [0, 1] and fit_report["fit_version"] == 2
    assert all(row["smoothness_last"] > 0 and row["td_error_last"] > 0 for row in fit_report["per_seed"])
    assert cli.main([a for a in robust if a != "--json"]) == 0  # the table, with Q_R's fit (read from the cache)
    table = capsys.readouterr().out
    assert "robust_critic" in table and "robust_critic_fit seed 1: td_error_first" in table, table
    bad = [
        (["--attacks", "robust_critic", "--rc-next-action", "greedy"], "next_action must be buffer or policy"),
        (["--attacks", "critic,fgsm"], "unknown attack(s) fgsm; valid: clean, random"),
        (["--eps", "-0.1"], "--eps must be a non-negative number (got -0.1)"),
        (["--steps", "-2"], "--steps must be a non-negative integer (got -2)"),
        (["--attacks", "robust_critic", "--rc-transitions", "99999999"], "raise episodes (--rc-episodes)"),
        (["--env", "walker2d"], "is a Hopper-v5 run, not Walker2d-v5"),
    ]
    for extra, message in bad:
        assert cli.main(["attack", str(trained_run), "--episodes", "1", *extra]) == 2
        err = capsys.readouterr().err
        assert message in err, (extra, err)
    assert cli.main(["attack", "/no/such/run"]) == 2
    assert "no such run directory" in capsys.readouterr().err


def test_gaussian_kl_reduces_to_the_weighted_squared_distance_for_a_fixed_std():
    from orad.attacks import gaussian_kl, squared_action_distance

    log_std = jnp.log(jnp.array([0.5, 2.0]))
    mean_fn = lambda p, s: jnp.tanh(s[:, :ACT] * 3.0)  # noqa: E731
    kl = gaussian_kl(lambda p, s: (mean_fn(p, s), jnp.broadcast_to(log_std, (s.shape[0], ACT))))
    sigma_inv = jnp.diag(jnp.exp(-2 * log_std))
    obs = jax.random.normal(jax.random.key(0), (5, OBS))
    perturbed = obs + 0.05
    expected = 0.5 * squared_action_distance(sigma_inv)(mean_fn, None, obs, perturbed)
    np.testing.assert_allclose(kl(None, obs, perturbed), expected, rtol=1e-4, atol=1e-7)


def test_attack_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        AttackConfig().eps = 1.0


@pytest.mark.slow
def test_robust_critic_is_fitted_once_then_read_from_the_cache(trained_run):
    from orad.robust_critic import cache_file, examination_file, robust_critic_params

    policy = orad.load_policy(trained_run)
    config = RobustCriticConfig(transitions=400, episodes=2, fit_steps=100)
    messages = []
    first, info = robust_critic_params(policy, trained_run, config, log=messages.append)
    assert messages[0].startswith("robust critic: fitting Q_R, 100 TD steps")
    assert messages[1].startswith("robust critic: examining") and cache_file(trained_run, config, 0).is_file()
    assert messages[2:] == [m for m in messages[2:] if " TD steps, relative TD error " in m]  # its progress
    assert not examination_file(trained_run, config, 0).exists()  # kept only while the fit is in progress
    assert messages[-1].startswith("robust critic: 100/100 TD steps")
    fitted = len(messages)
    second, _ = robust_critic_params(policy, trained_run, config, log=messages.append)
    assert len(messages) == fitted  # no second examination or fit
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = dataclasses.replace(config, smoothing=0.5)
    assert cache_file(trained_run, other, 0) != cache_file(trained_run, config, 0)  # settings are part of the key
    assert len(info["relative_td_error_per_chunk"][0]) == 10
    assert len(info["smoothness_per_chunk"][0]) == 10


def test_actor_attack_maximizes_the_gaussian_kl_when_the_std_depends_on_the_state():
    """A 1-D Gaussian actor with mean(s) = s_0 and log_std(s) = 5 s_1. Along s~_1 the KL(pi(.|s) || pi(.|s~))
    is convex, so its maxima lie on the ball's faces: the KL attack climbs from its random start to a face
    (never below where it started), with |s~_0 - s_0| = eps; the squared-distance (MSE) attack sees only the
    mean, so it leaves s~_1 at its random start and reaches a smaller KL on every row."""
    from orad.attacks import gaussian_kl

    distribution = lambda p, s: (s[:, :1], 5.0 * s[:, 1:2])  # noqa: E731  (mean, log_std)
    kl = gaussian_kl(distribution)
    obs = jax.random.normal(jax.random.key(0), (64, 2))
    config = AttackConfig(eps=0.1, steps=10, step_size=0.05)
    mean_action = lambda p, s: jnp.tanh(s[:, :1])  # noqa: E731
    with_kl = make_attack("actor", AttackModel(actor=mean_action, q=None, action_divergence=kl), config)
    with_mse = make_attack("actor", AttackModel(actor=mean_action, q=None), config)
    params = {"actor": {}}
    kl_obs, mse_obs = (attack(params, obs, jax.random.key(1)) for attack in (with_kl, with_mse))
    np.testing.assert_allclose(jnp.abs(kl_obs - obs), 0.1, atol=1e-5)  # a corner of the ball
    np.testing.assert_allclose(jnp.abs(mse_obs[:, 0] - obs[:, 0]), 0.1, atol=1e-5)
    assert float((jnp.abs(mse_obs[:, 1] - obs[:, 1]) < 0.09).mean()) > 0.5  # the MSE attack ignores the std
    reached_kl, reached_mse = kl({}, obs, kl_obs), kl({}, obs, mse_obs)
    assert bool((reached_kl >= reached_mse - 1e-6).all())
    assert float(reached_kl.mean()) > 1.5 * float(reached_mse.mean()), (reached_kl.mean(), reached_mse.mean())


def test_each_algorithm_attacks_its_actor_with_its_own_divergence():
    """CQL (a Gaussian actor with state-dependent std) is attacked with the KL, TD3+BC and BCQ's surrogate with
    the squared action distance; on a freshly initialized CQL actor the KL attack reaches a larger KL than the
    squared-distance attack, and evaluations record the divergence in their protocol."""
    from orad.algos import get_algorithm
    from orad.attacks import gaussian_kl
    from orad.experiments.spec import EvalSettings

    assert {a: get_algorithm(a).actor_divergence for a in ("td3bc", "cql", "bcq")} == {
        "td3bc": "squared_distance", "cql": "gaussian_kl", "bcq": "squared_distance"}
    algo = get_algorithm("cql")
    config = algo.config_cls(hidden=(32, 32))
    state = algo.init(config, jax.random.key(0), 11, 3)
    model = algo.attack_model(config)
    assert model.action_divergence is not None
    assert get_algorithm("td3bc").attack_model(get_algorithm("td3bc").config_cls()).action_divergence is None
    obs = jax.random.normal(jax.random.key(1), (128, 11))
    attack_config = AttackConfig(eps=0.1, steps=10, step_size=0.02)
    params = {"actor": algo.actor_params(state), "critic": algo.critic_params(state)}
    kl = gaussian_kl(lambda p, s: algo.action_distribution(config, p, s))
    reached = {}
    for name, attack_model in (("kl", model), ("mse", model._replace(action_divergence=None))):
        perturbed = make_attack("actor", attack_model, attack_config)(params, obs, jax.random.key(2))
        reached[name] = float(kl(params["actor"], obs, perturbed).mean())
    assert reached["kl"] > 1.2 * reached["mse"], reached
    settings = EvalSettings(("actor",), (0.05,), 10, 5, None)
    assert '"divergence": "gaussian_kl"' in settings.protocol("actor", "cql")
    assert '"divergence": "squared_distance"' in settings.protocol("actor", "td3bc")


def test_zero_order_attacks_need_no_gradient_and_sit_between_random_and_the_analytic_worst_case():
    """On the linear model whose worst case is known: the zero-order critic attack's Q lies between the analytic
    minimum and the mean Q of uniform random points of the ball; the zero-order actor attack moves the action
    more than those random points do; neither is differentiated (a policy with no gradient is attacked too)."""
    rng = np.random.default_rng(1)
    a_matrix, w = jnp.asarray(rng.normal(size=(OBS, ACT))), jnp.asarray(rng.normal(size=ACT))
    no_gradient = jax.custom_jvp(lambda s, p: s @ p)  # an actor that refuses differentiation
    no_gradient.defjvp(lambda primals, tangents: (_ for _ in ()).throw(AssertionError("differentiated")))
    model = AttackModel(actor=lambda p, s: no_gradient(s, p), q=lambda p, s, a: a @ p)
    obs = jnp.asarray(rng.normal(size=(64, OBS)))
    config = AttackConfig(eps=0.05)
    params = {"actor": a_matrix, "critic": w}
    q_of = lambda s_tilde: (s_tilde @ a_matrix) @ w  # noqa: E731
    worst = q_of(obs) - 0.05 * jnp.abs(a_matrix @ w).sum()  # the analytic minimum: the corner
    random = make_attack("random_uniform", model, config)
    random_q = jnp.stack([q_of(random(params, obs, jax.random.key(k))) for k in range(8)]).mean(axis=0)
    zero_order = make_attack("zero_order_critic", model, config)(params, obs, jax.random.key(0))
    assert float(jnp.abs(zero_order - obs).max()) <= 0.05 + 1e-6
    assert bool((q_of(zero_order) >= worst - 1e-5).all()) and float(q_of(zero_order).mean()) < float(random_q.mean())
    moved = lambda s_tilde: ((s_tilde - obs) @ a_matrix) ** 2  # noqa: E731
    actor_attack = make_attack("zero_order_actor", model, config)(params, obs, jax.random.key(0))
    random_moves = jnp.stack([moved(random(params, obs, jax.random.key(k))).sum(-1) for k in range(8)]).mean()
    assert float(moved(actor_attack).sum(-1).mean()) > float(random_moves)
