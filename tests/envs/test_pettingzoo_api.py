"""PettingZoo's own conformance tests over 2-D and 3-D configurations."""

import functools
import types

import pytest
from conftest import ENV_FORMATIONS
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
    state_test,
)

import formation_env

CONFIGS = [
    pytest.param(dict(formation=name, local_frames=frames), id=f"{name}-{'local' if frames else 'world'}")
    for name in ENV_FORMATIONS
    for frames in (False, True)
] + [pytest.param(dict(formation="pentagon", reward_mode="local", terminate_on_convergence=True), id="local-reward")]


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_parallel_api(kwargs):
    parallel_api_test(formation_env.parallel_env(**kwargs), num_cycles=400)


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_aec_api(kwargs):
    api_test(formation_env.env(**kwargs), num_cycles=100)


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_seed(kwargs):
    seed_test(functools.partial(formation_env.env, **kwargs), num_cycles=50)
    parallel_seed_test(functools.partial(formation_env.parallel_env, **kwargs), num_cycles=50)


@pytest.mark.parametrize("kwargs", CONFIGS[:4])
def test_state(kwargs):
    state_test(formation_env.env(**kwargs), formation_env.parallel_env(**kwargs))


@pytest.mark.parametrize("formation", ["hexagon", "double_tetrahedron"])
def test_max_cycles(formation):
    mod = types.SimpleNamespace(
        parallel_env=functools.partial(formation_env.parallel_env, formation=formation),
        env=functools.partial(formation_env.env, formation=formation),
    )
    max_cycles_test(mod)


@pytest.mark.parametrize("formation", ["hexagon", "double_tetrahedron"])
def test_render(formation):
    render_test(functools.partial(formation_env.env, formation=formation))
