"""What is run on top of the library and the reference policies.

``formation_env`` is the environment and the exact simulator, ``baselines`` the policies that act in
it; this package holds what the project *does* with them, one concern per subpackage:

| module | what |
|---|---|
| ``experiments.paper`` | the paper reproduced: claims, figures, the ``solve_ivp`` reference, sampled vs exact |
| ``experiments.evaluation`` | the evaluation protocol, its statistics, Pareto fronts and figures |
| ``experiments.training`` | PPO training (Stable-Baselines3, Ray RLlib) into run folders |
| ``experiments.robustness`` | the sensing-and-actuation study |
| ``experiments.double_integrator`` | the double-integrator sweep |
| ``experiments.bench`` | benchmarks (environments, training) and the soak test |

The command line (``formation_cli``) parses arguments and calls these; nothing in ``formation_env``
or ``baselines`` imports from here.
"""
