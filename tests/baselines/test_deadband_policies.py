"""The noise-aware policies (DeadbandTrigger, MarginDeadbandTrigger) and their specs: eps from the env's noise."""

import numpy as np
import pytest

from baselines import DeadbandTrigger, MarginDeadbandTrigger
from baselines.policies import certificate
from baselines.rollout import run_batch
from baselines.specs import policy_from_spec
from formation_env import parallel_env
from formation_env.core.events import DEADBAND_KAPPA, deadband_eps

KW = dict(init="perturbed", local_frames=True, max_cycles=300)


def test_without_noise_auto_is_the_papers_rule_episode_for_episode():
    """``eps="auto"`` in a noise-free env is eps = 0: the paper's rule (and the margin rule), the same episodes."""
    seeds = list(range(6))
    for spec, reference in (("deadband", "paper"), ("margin-deadband", "margin"), ("deadband:3", "paper")):
        got, want = run_batch(policy_from_spec(spec), seeds, **KW), run_batch(policy_from_spec(reference), seeds, **KW)
        for a, b in zip(got, want):
            assert a["events_per_agent"] == b["events_per_agent"] and a["convergence_time"] == b["convergence_time"]
        policy = policy_from_spec(spec).bind(parallel_env(**KW))
        assert not np.any(policy.rule.b)


@pytest.mark.parametrize("cls", [DeadbandTrigger, MarginDeadbandTrigger])
def test_auto_reads_the_envs_noise_and_formation(cls):
    env = parallel_env(**KW, sensing_noise=0.004)
    policy = cls(kappa=2.0).bind(env)
    np.testing.assert_allclose(policy.rule.b, deadband_eps(env.formation, 0.004, 2.0), rtol=1e-15)
    assert policy.rule.b.shape == (env.formation.n,) and policy.rule.theta == 0
    assert cls().kappa == DEADBAND_KAPPA
    fixed = cls(eps=0.5).bind(env)  # (a number: that offset, whatever the noise)
    assert float(fixed.rule.b) == 0.5


def test_under_noise_the_deadband_fires_far_less_than_the_paper_after_convergence():
    kw = {**KW, "max_cycles": 600, "sensing_noise": 2e-3}
    seeds = list(range(4))
    counts = {}
    for spec in ("paper", "deadband:1"):
        episodes = run_batch(policy_from_spec(spec), seeds, **kw)
        counts[spec] = np.mean([np.mean(m["events_per_agent"]) for m in episodes])
    assert counts["deadband:1"] < 0.5 * counts["paper"]


@pytest.mark.parametrize(
    "spec, name, cls, kappa",
    [
        ("deadband", "deadband", DeadbandTrigger, DEADBAND_KAPPA),
        ("deadband:3", "deadband:3", DeadbandTrigger, 3.0),
        ("deadband:0", "deadband:0", DeadbandTrigger, 0.0),
        ("margin-deadband", "margin-deadband", MarginDeadbandTrigger, DEADBAND_KAPPA),
        ("margin-deadband:0.5", "margin-deadband:0.5", MarginDeadbandTrigger, 0.5),
        ("shielded:deadband:2", "shielded:deadband:2", None, None),
    ],
)
def test_specs(spec, name, cls, kappa):
    policy = policy_from_spec(spec)
    assert policy.name == name
    if cls is not None:
        assert type(policy) is cls and policy.kappa == kappa and policy.auto


@pytest.mark.parametrize(
    "spec, match",
    [
        ("deadband:-1", "kappa must be >= 0"),
        ("deadband:x", "'x' is not a number"),
        ("deadband:inf", "not finite"),
        ("margin-deadband:nan", "not finite"),
        ("deadband:", "ends with ':'"),
        ("deadbnd", "unknown policy 'deadbnd'"),
    ],
)
def test_bad_specs_are_refused(spec, match):
    with pytest.raises(ValueError, match=match):
        policy_from_spec(spec)


def test_bad_constructor_arguments_are_refused():
    with pytest.raises(ValueError, match="eps must be 'auto' or a number"):
        DeadbandTrigger(eps="floor")
    with pytest.raises(ValueError, match="eps must be a finite offset >= 0"):
        DeadbandTrigger(eps=-1.0)
    with pytest.raises(TypeError, match="kappa must be a number"):
        MarginDeadbandTrigger(kappa="3")


def test_an_offset_rule_carries_no_certificate():
    """With eps > 0 (or auto before it is known) no margin certificate; eps = 0 is the homogeneous rule's."""
    noisy, clean = parallel_env(**KW, sensing_noise=1e-3), parallel_env(**KW)
    assert certificate(policy_from_spec("deadband")) is None  # (auto, unbound: eps unknown)
    assert certificate(policy_from_spec("deadband").bind(noisy)) is None
    assert certificate(policy_from_spec("margin-deadband").bind(noisy)) is None
    assert certificate(DeadbandTrigger(eps=0.1)) is None and certificate(MarginDeadbandTrigger(eps=0.1)) is None
    paper = certificate(policy_from_spec("paper"))
    assert certificate(policy_from_spec("deadband").bind(clean)) == pytest.approx(paper)
    assert certificate(DeadbandTrigger(eps=0.0)) == pytest.approx(paper)
    assert certificate(policy_from_spec("margin-deadband").bind(clean)) == pytest.approx(0.14)
    assert certificate(policy_from_spec("shielded:deadband").bind(noisy)) == pytest.approx(0.14)  # (the shield's)
