"""The core's event functions: formulas, parameters, batching."""

import numpy as np
import pytest

from formation_env.core import centralized, distributed, make_trigger, modified, periodic


def test_values_follow_the_paper():
    rng = np.random.default_rng(0)
    delta, grad = rng.standard_normal((5, 3)), rng.standard_normal((5, 3))
    dsq, gsq = (delta**2).sum(-1), (grad**2).sum(-1)
    t = 0.3
    np.testing.assert_allclose(distributed(0.8, 0.6).value(dsq, gsq, t), dsq - 0.8 * 0.6 * 1.4 * gsq)
    np.testing.assert_allclose(
        modified(0.8, 0.6, 1.0, 10.0).value(dsq, gsq, t), dsq - 0.8 * 0.6 * 1.4 * gsq - 2 * 0.6 * 1.0 * np.exp(-10 * t)
    )
    # centralized: ||delta|| >= gamma ||g|| on the stacked vectors
    fires = centralized(0.6).fires(delta, grad, t)
    assert fires.shape == (5,) and len(set(fires)) == 1
    assert fires[0] == (np.linalg.norm(delta) >= 0.6 * np.linalg.norm(grad))


def test_per_agent_parameters_and_batching():
    rule = distributed(gamma=[0.1, 0.9], a=0.5)
    dsq = np.array([[0.5, 0.5], [0.05, 0.05]])
    gsq = np.ones((2, 2))
    # c = gamma a (2 - a) = [0.075, 0.675]
    np.testing.assert_array_equal(rule.value(dsq, gsq, np.zeros(2)) >= 0, [[True, False], [False, False]])
    with pytest.raises(ValueError, match="gamma has 2 entries, the formation has 5 agents"):
        rule.check_agents(5)


def test_combine_is_linear_so_it_applies_to_coefficients():
    rule = modified(gamma=[0.2, 0.4, 0.6], a=0.5)
    rng = np.random.default_rng(1)
    dd, gg = rng.standard_normal((3, 7)), rng.standard_normal((3, 7))
    s = 0.37
    powers = s ** np.arange(7)
    coef = rule.combine(dd, gg, axis=-2) @ powers
    direct = rule.combine(dd @ powers, gg @ powers)
    np.testing.assert_allclose(coef, direct)


@pytest.mark.parametrize(
    "name,kwargs,match",
    [
        ("distributed", dict(gamma=1.0), r"gamma must lie in \(0.0, 1.0\), got 1.0"),
        ("distributed", dict(gamma=0.0), r"gamma must lie in \(0.0, 1.0\), got 0.0"),
        ("distributed", dict(a=1.5), r"a must lie in \(0.0, 1.0\), got 1.5"),
        ("distributed", dict(a=[0.5, -0.1]), r"a must lie in \(0.0, 1.0\), got -0.1"),
        ("centralized", dict(gamma=-0.6), r"gamma must lie in \(0.0, 1.0\)"),
        ("modified", dict(v=0.0), r"v must be greater than 0.0, got 0.0"),
        ("modified", dict(theta=-10), "theta must be greater than 0.0, got -10"),
        ("modified", dict(theta=np.nan), "theta must be greater than 0.0, got nan"),
        ("periodic", dict(period=0), "period must be greater than 0.0, got 0"),
    ],
)
def test_bad_parameters_name_the_value(name, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_trigger(name, **kwargs)


def test_unknown_trigger_and_parameter():
    with pytest.raises(ValueError, match="unknown trigger 'lazy'; expected one of centralized, distributed"):
        make_trigger("lazy")
    with pytest.raises(TypeError, match=r"the centralized trigger takes \['gamma'\], got unknown \['a'\]"):
        make_trigger("centralized", a=0.5)
    with pytest.raises(TypeError, match="gamma must be a number"):
        distributed(gamma="high")
    assert periodic(0.02).period == 0.02


@pytest.mark.parametrize(
    "name,kwargs,error,match",
    [
        ("distributed", dict(gamma="0.5"), TypeError, r"gamma must be a number or an array of numbers, got '0.5'"),
        ("centralized", dict(gamma=True), TypeError, "gamma must be a number.*got True"),
        ("distributed", dict(a=[0.5, True]), TypeError, r"a must be a number.*got \[0.5, True\]"),
        ("modified", dict(v=np.bool_(True)), TypeError, "v must be a number"),
        ("modified", dict(theta=np.inf), ValueError, "theta must be greater than 0.0, got inf"),
        ("modified", dict(v=-1.0), ValueError, "v must be greater than 0.0, got -1.0"),
        ("threshold", dict(c=np.nan), ValueError, "c must be greater than 0.0, got nan"),
        ("threshold", dict(c=-0.5), ValueError, "c must be greater than 0.0, got -0.5"),
        ("threshold", dict(c="1"), TypeError, "c must be a number"),
        ("periodic", dict(period=np.inf), ValueError, "period must be greater than 0.0, got inf"),
        ("periodic", dict(period=False), TypeError, "period must be a number"),
        ("distributed", dict(gamma=1 + 0j), TypeError, "gamma must be a number"),
    ],
)
def test_lenient_parameters_are_refused(name, kwargs, error, match):
    with pytest.raises(error, match=match):
        make_trigger(name, **kwargs)


@pytest.mark.parametrize(
    "value,error,match",
    [
        ("1", TypeError, "x must be a number"),
        (True, TypeError, "x must be a number"),
        (np.nan, ValueError, "x must be > 0, finite, got nan"),
        (np.inf, ValueError, "got inf"),
        (-1.0, ValueError, "x must be > 0"),
        (0.0, ValueError, "x must be > 0"),
        ([1.0], ValueError, "x must be a scalar"),
    ],
)
def test_check_real(value, error, match):
    from formation_env.core.events import check_real

    with pytest.raises(error, match=match):
        check_real("x", value, low=0.0)
    assert check_real("x", 0.0, low=0.0, inclusive=True) == 0.0
    assert check_real("x", np.inf, low=0.0, allow_inf=True) == np.inf


@pytest.mark.parametrize("name", ["centralized", "distributed", "modified", "threshold"])
def test_no_event_where_the_update_would_change_nothing(name):
    """At an equilibrium (delta = g = 0) '0 >= c * 0' would fire every step; only a stale input fires."""
    rule = make_trigger(name)
    zero = np.zeros((4, 3))
    fires = rule.fires(zero, zero, 100.0)  # late: the modified rule's decay term has underflowed
    assert fires.shape == (4,) and not fires.any()
    delta = zero.copy()
    delta[1, 0] = 1e-100  # any staleness at all, with g = 0, is an event
    expect = [True] * 4 if rule.team else [False, True, False, False]
    np.testing.assert_array_equal(rule.fires(delta, zero, 100.0), expect)


def test_periodic_has_one_default_period():
    """``periodic()`` and ``make_trigger("periodic")`` agree (0.05 s diverged on the paper's scenario)."""
    from formation_env.core.events import make_trigger, periodic

    assert periodic().period == make_trigger("periodic").period == 0.01
