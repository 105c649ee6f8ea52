"""The margin rule: fire when the held input no longer descends by a margin, ``-g_i . u_i <= sigma |g_i|^2``.

Its law (docs/margin.md): while no agent fires, ``dV/dt = sum_i g_i . u_i <= -sigma sum_i |g_i|^2``
(single integrator); at the paper's ``sigma = (1 - gamma)(2 - a) / 2`` its condition is implied by the
paper's distributed one, so it never fires before the paper's rule.
"""

import numpy as np
import pytest
from conftest import random_run_folder
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines import MarginTrigger
from baselines.specs import policy_from_spec
from formation_env import parallel_env, simulate
from formation_env.core import make_formation, make_trigger
from formation_env.core.events import paper_margin
from formation_env.core.geometry import edge_vectors, gradient_from_edge_errors

vectors = st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3).map(np.array)


def test_the_papers_margin_is_its_proofs_constant():
    assert paper_margin(0.8, 0.6) == pytest.approx(0.14, abs=1e-15)
    assert paper_margin(0.5, 0.5) == pytest.approx(0.375, abs=1e-15)
    assert make_trigger("margin").params["sigma"] == pytest.approx(paper_margin())


@settings(max_examples=300, deadline=None)
@given(g=vectors, u=vectors, sigma=st.floats(0.01, 0.99))
def test_the_rule_is_the_margin_condition(g, u, sigma):
    """``f = |delta|^2 - (1 - 2 sigma)|g|^2 - |u|^2 >= 0`` with ``delta = -u - g`` is ``-g . u <= sigma |g|^2``
    (wherever the two sides are not within roundoff of each other)."""
    delta = -u - g
    lhs, rhs = -g @ u, sigma * (g @ g)
    scale = (g @ g) + (u @ u)
    if abs(lhs - rhs) <= 1e-9 * scale or not delta.any():
        return
    fires = make_trigger("margin", sigma=sigma).fires(delta[None], g[None], 0.0)[0]
    assert fires == (lhs <= rhs)


unit = (
    st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3)
    .map(np.array)
    .filter(lambda v: np.linalg.norm(v) > 1e-3)
)


@settings(max_examples=300, deadline=None)
@given(
    g=vectors.filter(lambda v: np.linalg.norm(v) > 1e-3),
    direction=unit,
    r=st.floats(0.0, 0.999),
    gamma=st.floats(0.05, 0.95),
    a=st.floats(0.05, 0.95),
)
def test_where_the_papers_rule_holds_the_margin_rule_holds_too(g, direction, r, gamma, a):
    """Inside the paper's region, ``|delta| = r sqrt(c) |g|`` with ``c = gamma a (2 - a)`` and r < 1 (so the
    paper's rule does not fire), the margin rule does not fire at the proof's sigma* = (1 - gamma)(2 - a)/2, nor
    at the Cauchy-Schwarz bound 1 - sqrt(c) (>= sigma*): the margin rule at sigma* holds at least as long."""
    c = gamma * a * (2 - a)
    delta = r * np.sqrt(c) * np.linalg.norm(g) * direction / np.linalg.norm(direction)
    u = -g - delta
    paper = make_trigger("distributed", gamma=gamma, a=a).fires(delta[None], g[None], 0.0)[0]
    assert not paper
    assert 1 - np.sqrt(c) >= paper_margin(gamma, a) - 1e-12
    for sigma in (paper_margin(gamma, a), (1 - np.sqrt(c)) * (1 - 1e-9)):
        lhs, rhs = -g @ u, sigma * (g @ g)
        if lhs - rhs <= 1e-9 * (g @ g):  # (within roundoff of the boundary: r near 1 at the tight sigma)
            continue
        assert not make_trigger("margin", sigma=sigma).fires(delta[None], g[None], 0.0)[0]


@pytest.mark.numerics
def test_the_exact_event_times_are_scipys():
    """The margin rule's |u|^2 term in the exact simulator against solve_ivp with the rule's event functions
    (the independent implementation every rule is checked against): the same events over 1.5 s."""
    scipy_reference = pytest.importorskip("experiments.paper.scipy_reference")
    r = simulate("double_tetrahedron", "margin", 1.5)
    ref, _ = scipy_reference.simulate_scipy("double_tetrahedron", "margin", 1.5)
    ours = [t[t <= 1.5] for t in r.event_times]
    assert [len(t) for t in ours] == [len(t) for t in ref]
    for a, b in zip(ours, ref):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)


@pytest.mark.parametrize("sigma", [0.0, 1.0, -0.1, float("nan")])
def test_a_sigma_outside_the_open_unit_interval_is_refused(sigma):
    with pytest.raises(ValueError, match="sigma"):
        make_trigger("margin", sigma=sigma)
    with pytest.raises(ValueError, match="sigma|not finite"):
        policy_from_spec(f"margin:{sigma}")


@pytest.mark.numerics
@settings(max_examples=12, deadline=None)
@given(
    shape=st.sampled_from(["triangle", "square", "hexagon", "tetrahedron", "double_tetrahedron", "octahedron"]),
    seed=st.integers(0, 2**16),
    sigma=st.floats(0.02, 0.9),
)
def test_v_decreases_at_the_margins_rate_along_exact_trajectories(shape, seed, sigma):
    """``dV/dt = sum_i g_i . u_i <= -sigma sum_i |g_i|^2`` at dense times between the exact simulator's
    events (the inputs are held, so ``dV/dt`` is exact there), up to roundoff of the sums. ``g`` is built from
    the simulator's exact errors (``errors_at``), not from positions, whose squared distances lose the errors
    to roundoff once they near 1e-16."""
    f = make_formation(shape)
    p0 = f.perturbed_positions(np.random.default_rng(seed), 0.3)
    horizon = 8.0 / f.time_unit  # 8 time units: well past convergence
    r = simulate(f, "margin", horizon, p0=p0, sigma=sigma)
    assert r.status == "ok", r.message
    ts = np.linspace(0.0, r.end_time, 1501)
    k = np.searchsorted(r.times, ts, side="right") - 1
    for t, kk in zip(ts, k):
        g = gradient_from_edge_errors(edge_vectors(r.positions_at(t), f.graph), r.errors_at(t), f.graph)
        u = r.inputs[kk]
        gg = np.sum(g * g)
        vdot = np.sum(g * u)
        assert vdot <= -sigma * gg + 1e-9 * (gg + np.sum(u * u)), (t, vdot, -sigma * gg)


@pytest.mark.numerics
def test_the_exact_run_converges_with_fewer_events_than_the_paper_on_its_scenario():
    """On the paper's scenario over 3 s: converged, and (a property of this start, not a law) fewer events than
    the paper's distributed rule at the same guarantee."""
    margin = simulate("double_tetrahedron", "margin", 3.0)
    paper = simulate("double_tetrahedron", "distributed", 3.0)
    assert margin.status == paper.status == "ok"
    assert margin.metrics["convergence_time"] is not None
    assert sum(margin.metrics["events_per_agent"]) < sum(paper.metrics["events_per_agent"])


def test_the_sampled_policy_acts_as_the_rule_from_each_agents_row():
    env = parallel_env(local_frames=True, init="perturbed")
    policy = MarginTrigger(sigma=0.2).bind(env)
    fired = checked = 0
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        for _ in range(60):  # hold: the inputs go stale until some lose their margin
            o = np.stack([obs[a] for a in env.possible_agents])
            held = env.layout.split(o.astype(np.float64))["held_input"]
            g = env.layout.gradient(o)
            lhs, rhs = (held * -g).sum(-1), 0.2 * (g * g).sum(-1)
            clear = np.abs(lhs - rhs) > 1e-6 * (np.abs(lhs) + rhs)  # (float32 observations: skip the boundary)
            np.testing.assert_array_equal(policy.act(o)[clear], (lhs <= rhs)[clear])
            fired, checked = fired + (lhs <= rhs).sum(), checked + lhs.size
            obs, *_ = env.step(dict.fromkeys(env.agents, 0))
            if not env.agents:
                break
    assert 0 < fired < checked  # both branches exercised


@pytest.mark.numerics
def test_the_margin_rule_runs_on_the_double_integrator():
    """For the double integrator the rule is applied to the law's ``G_i`` (``-G_i . u_i <= sigma |G_i|^2``); no
    bound on the energy follows from it (docs/margin.md), but it runs and, here, converges."""
    r = simulate("double_tetrahedron", "margin", 20.0, dynamics="double")  # (13.6 s here; the paper's 7.8 s)
    assert r.status == "ok", r.message
    assert r.metrics["convergence_time"] is not None


# ------------------------------------------------------------------ the shield
def test_a_shielded_policy_fires_where_it_would_or_where_the_margin_rule_does():
    from baselines import AlwaysTrigger, NeverTrigger, Shielded, ThresholdTrigger
    from formation_env.vector import FormationVecEnv

    env = FormationVecEnv(6, init="perturbed", local_frames=True)
    obs, _ = env.reset(seed=list(range(6)))
    margin = MarginTrigger().bind(env)
    inner = ThresholdTrigger(c=1.5).bind(env)  # (past the paper's bound: it holds inputs too long)
    shielded = Shielded(ThresholdTrigger(c=1.5)).bind(env)
    forced_seen = 0
    for _ in range(80):
        want = shielded.act(obs)
        np.testing.assert_array_equal(want, inner.act(obs) | margin.act(obs))
        np.testing.assert_array_equal(shielded.forced(obs), (margin.act(obs) == 1) & (inner.act(obs) == 0))
        forced_seen += shielded.forced(obs).sum()
        obs, *_ = env.step(want)
    assert forced_seen > 0  # (the shield fired where the threshold rule held too long)
    np.testing.assert_array_equal(Shielded(AlwaysTrigger()).bind(env).act(obs), np.ones_like(want))
    np.testing.assert_array_equal(Shielded(NeverTrigger()).bind(env).act(obs), margin.act(obs))


def test_shielding_never_is_the_margin_rule_episode_for_episode():
    from baselines.rollout import run_batch

    kw = dict(init="perturbed", local_frames=True, max_cycles=300)
    a = run_batch(policy_from_spec("shielded:never"), range(5), **kw)
    b = run_batch(policy_from_spec("margin"), range(5), **kw)
    assert [m["events_per_agent"] for m in a] == [m["events_per_agent"] for m in b]
    assert all(m["convergence_time"] is not None for m in a)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("shielded:", "takes one policy spec"),
        ("shielded:shielded:paper", "takes one policy spec"),
        ("shielded:nope", "unknown"),
    ],
)
def test_bad_shielded_specs_are_refused(spec, match):
    with pytest.raises(ValueError, match=match):
        policy_from_spec(spec)


def test_shielded_specs_wrap_any_policy_and_keep_their_name():
    from baselines import LearnedPolicy, Shielded

    p = policy_from_spec("shielded:learned")
    assert isinstance(p, Shielded) and isinstance(p.policy, LearnedPolicy) and p.name == "shielded:learned"
    assert p.sigma == pytest.approx(paper_margin())


@pytest.mark.parametrize(
    "spec, sigma",
    [
        ("margin", 0.14),
        ("margin:0.3", 0.3),
        ("shielded:learned", 0.14),
        ("shielded:never", 0.14),
        ("paper", 1 - np.sqrt(0.8 * 0.6 * 1.4)),  # Cauchy-Schwarz: 0.180 (the proof's Young bound: 0.14)
        ("distributed:0.5", 1 - np.sqrt(0.5 * 0.6 * 1.4)),
        ("threshold:0.5", 0.5),
        ("centralized", 0.4),
        ("always", 1.0),
        ("shielded:paper", 1 - np.sqrt(0.8 * 0.6 * 1.4)),
        ("modified", None),
        ("threshold:1.5", None),
        ("learned", None),
        ("periodic:0.02", None),
        ("descent", None),
    ],
)
def test_which_policies_carry_the_certificate(spec, sigma):
    from baselines.policies import certificate

    got = certificate(policy_from_spec(spec))
    assert got == (None if sigma is None else pytest.approx(sigma, abs=1e-12))


def test_evaluate_reports_the_certificate_per_policy(capsys):
    import json

    from formation_cli import main

    assert (
        main(
            [
                "evaluate",
                "--policy",
                "shielded:learned",
                "--policy",
                "paper",
                "--policy",
                "learned",
                "--episodes",
                "3",
                "--json",
                "-",
                "--quiet",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    rows = {r["policy"]: r["certified"] for r in report["results"]}
    assert rows == {"shielded:learned": pytest.approx(0.14), "paper": pytest.approx(0.18, abs=0.001), "learned": None}
    from formation_cli.evaluate import markdown

    table = {
        line.split(" | ")[1]: line.rstrip(" |").split(" | ")[-1]
        for line in markdown(report).splitlines()
        if line.startswith("| double_tetrahedron")
    }
    assert table == {"shielded:learned": "sigma 0.14", "paper": "sigma 0.18", "learned": "none"}


def test_nothing_is_certified_where_the_bound_does_not_hold():
    from experiments.evaluation.protocol import certified

    margin = policy_from_spec("margin")
    assert certified(margin, {}) == pytest.approx(0.14)
    for kw in (
        {"dynamics": "double"},
        {"sensing_noise": 0.01},
        {"actuation_delay": 2},
        {"event_dropout": 0.3},
        {"input_bound": 1.0},
    ):
        assert certified(margin, kw) is None, kw
    assert certified(policy_from_spec("learned"), {"shield_margin": 0.2}) == pytest.approx(0.2)


def test_shielded_learned_policies_keep_the_training_seed_check():
    """A shielded learned policy is still refused on its own training seeds (evaluate reads its config)."""
    from experiments.evaluation.protocol import check_disjoint_seeds

    with pytest.raises(ValueError, match="training"):
        check_disjoint_seeds(policy_from_spec("shielded:learned"), [5])


# ------------------------------------------------------------------ the shield in the environment
@pytest.mark.numerics
def test_the_environments_shield_forces_the_margin_rules_triggers():
    """``shield_margin=sigma``: with every agent holding, every event after t = 0 is forced by the shield, and
    the episodes are the margin rule's (decided from the float32 observations: equal here; on another CPU a
    decision at the rule's boundary may differ, hence the 2% slack); with every agent firing, none is forced."""
    from baselines import AlwaysTrigger, NeverTrigger
    from baselines.rollout import run_batch

    kw = dict(init="perturbed", local_frames=True, max_cycles=300)
    shielded = run_batch(NeverTrigger(), range(6), shield_margin=0.14, **kw)
    margin = run_batch(MarginTrigger(0.14), range(6), **kw)
    for s, m in zip(shielded, margin):
        assert [e - 1 for e in s["events_per_agent"]] == s["forced_events"]  # (t = 0 is every agent's first event)
        assert s["convergence_time"] is not None
        assert abs(sum(s["events_per_agent"]) - sum(m["events_per_agent"])) <= 0.02 * sum(m["events_per_agent"])
    always = run_batch(AlwaysTrigger(), range(2), shield_margin=0.14, **kw)
    assert all(sum(m["forced_events"]) == 0 for m in always)


def test_the_shield_says_which_triggers_it_forced():
    from formation_env.vector import FormationVecEnv

    env = FormationVecEnv(3, shield_margin=0.3, init="perturbed")
    env.reset(seed=[0, 1, 2])
    forced = 0
    for _ in range(50):
        _, _, _, _, infos = env.step(np.zeros((3, env.n_agents), dtype=np.int64))
        assert infos["forced"].shape == (3, env.n_agents) and infos["forced"].dtype == bool
        forced += int(infos["forced"].sum())
        np.testing.assert_array_equal(infos["events"] - 1, env._engine.forced)
    assert forced > 0
    par = parallel_env(shield_margin=0.3)
    _, infos = par.reset(seed=0)
    assert all(info["forced"] is False for info in infos.values())
    assert "forced" not in parallel_env().reset(seed=0)[1]["agent_0"]


@pytest.mark.parametrize(
    "value, error", [(1.0, ValueError), (-0.1, ValueError), (float("nan"), ValueError), ("x", TypeError)]
)
def test_a_bad_shield_margin_is_refused(value, error):
    with pytest.raises(error, match="shield_margin"):
        parallel_env(shield_margin=value)


def test_the_shield_is_an_environment_option_of_train_and_evaluate():
    from formation_env.config import parse_env_options

    assert parse_env_options(["shield_margin=0.14"]) == {"shield_margin": 0.14}


def test_a_learned_policy_acts_with_the_shield_it_was_trained_with(tmp_path):
    from baselines import LearnedPolicy
    from baselines.policies import certificate

    run = random_run_folder(tmp_path / "run", hidden=(8,), env_kwargs=[{"shield_margin": 0.2}])
    env = parallel_env(local_frames=True, init="perturbed")
    shielded, bare = LearnedPolicy(run).bind(env), LearnedPolicy(run, shield=0).bind(env)
    margin = MarginTrigger(0.2).bind(env)
    assert certificate(shielded) == pytest.approx(0.2) and certificate(bare) is None
    obs, _ = env.reset(seed=3)
    for _ in range(40):
        o = np.stack([obs[a] for a in env.possible_agents])
        np.testing.assert_array_equal(shielded.act(o), bare.act(o) | margin.act(o))
        obs, *_ = env.step(dict.fromkeys(env.agents, 0))
        if not env.agents:
            break
    with pytest.raises(ValueError, match="reads raw observations"):
        LearnedPolicy(run).bind(parallel_env(observation="invariant"))
    LearnedPolicy(run, shield=0).bind(parallel_env(observation="invariant"))  # (without it: fine)
    assert LearnedPolicy().shield is None  # (the shipped policy was trained without a shield)


@pytest.mark.parametrize("shield", [-0.1, 1.0, float("nan"), "0.2", True])
def test_a_bad_learned_shield_is_refused(shield):
    from baselines import LearnedPolicy

    with pytest.raises(ValueError, match="shield must be"):
        LearnedPolicy(shield=shield)


def test_shielded_needs_a_policy():
    from baselines import Shielded

    with pytest.raises(TypeError, match="Shielded wraps a baselines Policy, got str"):
        Shielded("paper")


def test_the_raw_observation_carries_the_forced_flag():
    """With ``shield_margin`` the raw row gains one last column, ``forced``, equal to ``infos["forced"]``; the
    rest of the row keeps the paper's layout (one column wider, nothing moved); the invariant row is unchanged."""
    from formation_env.vector import FormationVecEnv

    env = FormationVecEnv(3, shield_margin=0.3, init="perturbed")
    plain = FormationVecEnv(1, init="perturbed")
    assert env.layout.size == plain.layout.size + 1
    assert env.layout.slices()["forced"] == slice(plain.layout.size, plain.layout.size + 1)
    assert env.layout.columns()[:-1] == plain.layout.columns() and env.layout.columns()[-1] == "forced"
    obs, _ = env.reset(seed=[0, 1, 2])
    assert not env.layout.split(obs)["forced"].any()
    seen = 0
    for _ in range(50):
        obs, _, _, _, infos = env.step(np.zeros((3, env.n_agents), dtype=np.int64))
        np.testing.assert_array_equal(env.layout.split(obs)["forced"].astype(bool), infos["forced"])
        seen += int(infos["forced"].sum())
    assert seen > 0
    invariant = FormationVecEnv(1, shield_margin=0.3, observation="invariant")
    assert invariant.observation_space.shape == FormationVecEnv(1, observation="invariant").observation_space.shape


@pytest.mark.numerics
@settings(max_examples=20, deadline=None)
@given(sigma=st.floats(0.05, 0.6), seed=st.integers(0, 2**31 - 1))
def test_the_invariant_features_tell_when_the_shield_fires(sigma, seed):
    """The shield's condition ``-G . u <= sigma |G|^2`` is ``cos(u, -G) |u| / |G| <= sigma``: a function of the
    invariant features 0 and 2, so a policy on invariant observations knows when the shield will fire. Checked
    on the features of the row before each step against the agents the shield forced (away from the boundary
    and from the log-ratio clip, where float32 and the clip blur it)."""
    from formation_env.core import INVARIANT_FEATURES
    from formation_env.vector import FormationVecEnv

    env = FormationVecEnv(2, shield_margin=sigma, init="perturbed")
    obs, _ = env.reset(seed=[seed, seed + 1])
    cos, ratio = INVARIANT_FEATURES.index("descent_cosine"), INVARIANT_FEATURES.index("log_input_ratio")
    checked = 0
    for _ in range(60):
        f = env.layout.invariant(obs)
        score = f[..., cos] * 10.0 ** f[..., ratio]  # cos(u, -G) |u| / |G|
        clear = (np.abs(score - sigma) > 1e-3) & (np.abs(f[..., ratio]) < 1.9)
        obs, _, _, _, infos = env.step(np.zeros((2, env.n_agents), dtype=np.int64))
        np.testing.assert_array_equal(infos["forced"][clear], (score <= sigma)[clear])
        checked += int(clear.sum())
    assert checked > 0


def test_missed_fraction_counts_the_starts_the_reference_converges_on_and_the_policy_does_not():
    from experiments.evaluation.protocol import summarize

    def episode(seed, t):
        return {
            "seed": seed,
            "convergence_time": t,
            "events_to_convergence": None if t is None else [3, 3],
            "min_inter_event_time": 0.01,
            "diverged": False,
            "converged_at_end": t is not None,
            "events_per_agent": [5, 5],
            "return": -1.0,
            "control_effort": 1.0,
        }

    ref = [episode(0, 1.0), episode(1, 1.0), episode(2, None), episode(3, 2.0)]
    pol = [episode(0, None), episode(1, 0.5), episode(2, None), episode(3, None)]
    assert summarize(pol, ref)["missed_fraction"] == 0.5
    assert summarize(ref, ref)["missed_fraction"] == 0.0
    assert "missed_fraction" not in summarize(pol)
