"""Policies named by a string, as the command line takes them: ``paper``, ``threshold:1.2``, ``learned:PATH``."""

from __future__ import annotations

import math

from .learned import SHIPPED_NOISE_MODEL, LearnedPolicy
from .policies import POLICY_NAMES, Policy, Shielded, make_policy

__all__ = ["policy_from_spec", "SHIELD_PREFIX"]

#: ``shielded:SPEC``: the policy of SPEC with the margin rule at the paper's sigma as a shield.
SHIELD_PREFIX = "shielded:"


def policy_from_spec(spec: str) -> Policy:
    """A policy from ``name`` or ``name:PARAM``.

    ``paper`` (= ``distributed``, the paper's defaults), ``modified``,
    ``centralized``, ``distributed:GAMMA``, ``threshold:C``, ``descent``, ``margin:SIGMA``,
    ``deadband`` / ``deadband:KAPPA`` (the paper's rule plus the offset ``eps = KAPPA x`` the noise floor of the
    environment's sensing noise, set when bound; default KAPPA 10.83, :data:`formation_env.core.events.DEADBAND_KAPPA`;
    0 or no noise: the paper's rule), ``margin-deadband`` / ``margin-deadband:KAPPA`` (the margin rule at the
    paper's sigma with that offset),
    ``periodic:PERIOD``, ``always``, ``never``, ``learned`` (the shipped model), ``learned-noise`` (the one
    shipped for sensing noise)
    and ``learned:PATH`` (a run folder); ``shielded:SPEC`` is any of these with the margin rule at the paper's
    sigma as a shield (:class:`~baselines.policies.Shielded`: it fires also where the margin rule does).
    """
    if not isinstance(spec, str):
        raise TypeError(f"a policy spec is a string such as 'paper' or 'threshold:1.2', got {spec!r}")
    if spec.startswith(SHIELD_PREFIX):
        inner = spec[len(SHIELD_PREFIX) :]
        if not inner or inner.startswith(SHIELD_PREFIX):
            raise ValueError(f"policy spec {spec!r}: shielded: takes one policy spec, e.g. shielded:learned")
        shielded = Shielded(policy_from_spec(inner))
        shielded.name = spec
        return shielded
    name, colon, arg = spec.partition(":")
    if colon and not arg:
        raise ValueError(f"policy spec {spec!r} ends with ':'; give a parameter or drop the colon")
    known = ("paper", "learned", "learned-noise", *POLICY_NAMES, "shielded:SPEC")
    if name not in known:
        raise ValueError(
            f"unknown policy {spec!r}; expected one of {', '.join(known)} (some take ':PARAM', e.g. "
            "threshold:1.2, deadband:10, learned:PATH)"
        )
    if name == "learned":
        return LearnedPolicy(arg, name=f"learned:{arg}") if arg else LearnedPolicy()
    if name == "learned-noise":
        if arg:
            raise ValueError(f"'learned-noise' takes no parameter (it is the shipped run), got {spec!r}")
        return LearnedPolicy(SHIPPED_NOISE_MODEL, name="learned-noise")
    params = {
        "distributed": "gamma",
        "threshold": "c",
        "periodic": "period",
        "centralized": "gamma",
        "margin": "sigma",
        "deadband": "kappa",
        "margin-deadband": "kappa",
    }
    if name == "paper":
        if arg:
            raise ValueError("'paper' takes no parameter; use distributed:GAMMA")
        policy = make_policy("distributed")
    elif arg:
        if name not in params:
            raise ValueError(f"policy {name!r} takes no parameter, got {spec!r}")
        try:
            value = float(arg)
        except ValueError:
            raise ValueError(f"bad parameter in policy spec {spec!r}: {arg!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"bad parameter in policy spec {spec!r}: {arg!r} is not finite")
        policy = make_policy(name, **{params[name]: value})
    else:
        policy = make_policy(name)
    policy.name = spec
    return policy
