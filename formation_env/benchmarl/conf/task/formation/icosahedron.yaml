# BenchMARL task formation/icosahedron (formation_env.benchmarl.FormationTask.ICOSAHEDRON); the defaults are formation-env train's
defaults:
  - formation_config
  - _self_

formation: icosahedron
max_cycles: 500
dt: 0.01
init: perturbed
init_noise: 0.3
trigger_cost: 0.15
time_cost: 0.25
divergence_penalty: 5.0
error_weight: 0.0
convergence_tol: 0.001
reward_mode: team
local_frames: true
terminate_on_convergence: true
# the invariant features the agents observe (empty: formation_env.core.INVARIANT_FEATURES)
features: []
# any other formation_env.parallel_env argument (dynamics, sensing_noise, ...)
env_options: {}
# the critics' and mixers' state scaled by the formation's size (formation_env.benchmarl.StateNormalization)
normalize_state: true
