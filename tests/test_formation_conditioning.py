"""Random formations are well-conditioned; found realizations serve as targets; scale; messages."""

import numpy as np
import pytest

from formation_env import make_formation
from formation_env.core.rigidity import rigidity_margin
from formation_env.vector import FormationVecEnv

#: Dimensionless time (t * Formation.time_unit) given to a perturbed start to converge under
#: the always-trigger policy. The linearised flow contracts e at a rate ~ sigma_r(R)^2, and
#: sigma_r^2 / time_unit is >= ~0.03 for the n <= 20 shapes below (margin >= 0.04, sigma_max^2 /
#: time_unit >= ~5), so ln(noise / tol) = ln(100) needs <= ~150 units: 300 leaves a factor 2.
#: (Measured: every episode below converges by 120 units; today's random_2d:20:2 never does.)
HORIZON_UNITS = 300.0
#: Step of the sampled env in dimensionless time: small against 2 / (sigma_max^2 / time_unit)
#: (~0.2 here), so the always-trigger sampled law is a stable Euler step of the gradient flow.
STEP_UNITS = 0.02
#: Episodes per formation, and how many of them may fail ("nearly all").
EPISODES, ALLOWED_MISSES = 8, 1

SHAPES = [("random_2d", 6, 0), ("random_2d", 8, 0), ("random_2d", 20, 2),
          ("random_3d", 8, 0), ("random_3d", 12, 1), ("random_3d", 20, 2)]


def converged_fraction(f) -> float:
    dt = STEP_UNITS / f.time_unit
    steps = int(HORIZON_UNITS / STEP_UNITS)
    env = FormationVecEnv(EPISODES, formation=f, init="perturbed", init_noise=0.1, dt=dt, max_cycles=steps,
                          terminate_on_convergence=True, divergence_penalty=1e3)
    env.reset(seed=0)
    actions = np.ones((EPISODES, f.n), dtype=np.int64)
    result = np.full(EPISODES, np.nan)
    for _ in range(steps):
        *_, infos = env.step(actions)
        for b in np.flatnonzero(infos["done"] & np.isnan(result)):
            result[b] = infos["episode_metrics"][b]["convergence_time"] is not None
        if not np.isnan(result).any():
            break
    return float(np.nansum(result)) / EPISODES


@pytest.mark.parametrize("kind,n,seed", SHAPES, ids=[f"{k}:{n}:{s}" for k, n, s in SHAPES])
def test_random_formations_converge_under_the_always_trigger_policy(kind, n, seed):
    # Today's growth gave near-degenerate targets: random_2d:8:0 converged in 3/8 episodes, random_2d:20:2 in 0/8.
    f = make_formation(kind, n=n, seed=seed)
    assert converged_fraction(f) >= (EPISODES - ALLOWED_MISSES) / EPISODES


#: The margin of a random formation decays slowly with n (measured ~0.1 at n = 10, ~0.012 at
#: n = 100, ~0.002 at n = 1,000), but never collapses: margin * n stays above this.
MARGIN_TIMES_N = 0.5


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n", [6, 10, 20, 60])
def test_random_formations_are_far_from_degenerate(dim, n):
    # Today: random_2d:8:0 has margin 8e-4, random_2d n=20 2.4e-4 (library shapes 0.14-0.41).
    for seed in range(3):
        f = make_formation(f"random_{dim}d", n=n, seed=seed)
        assert rigidity_margin(f.target_positions, f.edges) * n >= MARGIN_TIMES_N, (dim, n, seed)
        assert f.distances.min() >= 0.3 and f.distances.max() <= 3.0
