"""A run that reads optional features: trained, recorded, loaded, acting the same from raw and invariant rows."""

import json

import numpy as np
import pytest

from baselines import LearnedPolicy
from baselines.learned import check_run_config
from formation_env.vector import FormationVecEnv

FEATURES = (
    "descent_cosine",
    "log_staleness_over_floor",
    "log_error_over_floor",
    "in_flight_fraction",
    "applied_descent_cosine",
    "last_trigger_ok",
)
OPTIONS = dict(sensing_noise=0.001, actuation_delay=2, event_dropout=0.3)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    pytest.importorskip("stable_baselines3")
    from experiments.training import TrainArgs, train

    out = tmp_path_factory.mktemp("run") / "extra"
    args = TrainArgs(
        formations=("square",),
        timesteps=3000,
        copies=2,
        n_steps=32,
        batch_size=64,
        n_epochs=1,
        net_arch=(8,),
        features=FEATURES,
        env_options=tuple(f"{k}={v}" for k, v in OPTIONS.items()),
        terminate_on_convergence=False,
        out=str(out),
        progress=False,
        verbose=0,
    )
    return train(args)


def test_the_run_records_its_features_and_loads(run):
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["features"] == list(FEATURES) and cfg["args"]["features"] == list(FEATURES)
    assert "features" not in cfg["env_kwargs"][0]  # (the env kwargs stay JSON scalars)
    policy = LearnedPolicy(run)
    assert policy.feature_names == FEATURES and policy.layers[0][0].shape == (8, len(FEATURES))


def test_it_acts_identically_on_raw_and_invariant_rows(run):
    policy = LearnedPolicy(run)
    kw = dict(formation="square", init="perturbed", **OPTIONS)
    raw = FormationVecEnv(3, **kw)
    inv = FormationVecEnv(3, observation="invariant", features=FEATURES, **kw)
    wider = FormationVecEnv(3, observation="invariant", features=tuple(reversed(FEATURES)) + ("log_local_error",), **kw)
    pols = [LearnedPolicy(run).bind(e) for e in (raw, inv, wider)]
    obs = [e.reset(seed=4)[0] for e in (raw, inv, wider)]
    for _ in range(60):
        acts = [p.act(o) for p, o in zip(pols, obs)]
        np.testing.assert_array_equal(acts[0], acts[1])
        np.testing.assert_array_equal(acts[0], acts[2])
        np.testing.assert_array_equal(pols[0].features(obs[0]), pols[1].features(obs[1]))
        obs = [e.step(acts[0])[0] for e in (raw, inv, wider)]
    assert policy.feature_names == pols[2].feature_names


def test_it_refuses_an_env_without_delay_or_without_its_features(run):
    with pytest.raises(ValueError, match=r"describe an actuation delay, and the env has none"):
        LearnedPolicy(run).bind(FormationVecEnv(1, formation="square", sensing_noise=0.001))
    six = FormationVecEnv(1, formation="square", observation="invariant", actuation_delay=2)
    with pytest.raises(ValueError, match=r"which the env's invariant rows do not hold"):
        LearnedPolicy(run).bind(six)


def test_bad_feature_names_are_refused_in_configs_and_training_args(tmp_path):
    from experiments.training import TrainArgs

    with pytest.raises(ValueError, match=r"field 'features' must be a list of distinct names"):
        check_run_config({"features": ["descent_cosine", "nope"]}, "config.json")
    assert check_run_config({"features": list(FEATURES)}, "config.json") is None
    with pytest.raises(ValueError, match=r"unknown \['nope'\]"):
        TrainArgs(features=("nope",), out=str(tmp_path / "a"))
    with pytest.raises(ValueError, match=r"describe an actuation delay, and the training env has none"):
        TrainArgs(features=("in_flight_fraction",), out=str(tmp_path / "b"))
