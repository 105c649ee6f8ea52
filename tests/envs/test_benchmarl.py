"""BenchMARL: the formation tasks, their metrics and state, ``train --backend benchmarl`` and the hydra plugin.

Needs the ``benchmarl`` extra (the TorchRL venv in CI); skipped elsewhere, unless
``FORMATION_ENV_REQUIRE_BENCHMARL=1`` (CI) makes a missing benchmarl a failure. Run as
``pytest -n 0 -m benchmarl tests/envs/test_benchmarl.py``.
"""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

if os.environ.get("FORMATION_ENV_REQUIRE_BENCHMARL") == "1":
    import benchmarl  # noqa: F401  (CI: the BenchMARL tests must run, not skip)
else:
    pytest.importorskip("benchmarl")

import torch  # noqa: E402
import yaml  # noqa: E402
from benchmarl.environments import task_config_registry  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type  # noqa: E402

from baselines.learned import LearnedPolicy  # noqa: E402
from experiments.training import TrainArgs  # noqa: E402
from experiments.training.args import EPISODE_METRICS  # noqa: E402
from experiments.training.benchmarl import EXPORTED, experiment_of, task_config_of, train_experiment  # noqa: E402
from experiments.training.rllib import CSV_FIELDS  # noqa: E402
from formation_env.benchmarl import (  # noqa: E402
    STATE_BOUND,
    TASK_CONFIG_DIR,
    FormationTask,
    FormationTaskConfig,
    StateNormalization,
    episode_log,
    export_actor,
)
from formation_env.core import FORMATION_NAMES, INVARIANT_FEATURES, resolve_formation  # noqa: E402
from formation_env.torchrl import GROUP, METRICS_KEY  # noqa: E402

pytestmark = pytest.mark.benchmarl

ROOT = Path(__file__).resolve().parents[2]

#: Short episodes that end by truncation and (loose tolerance, coarse step) by convergence.
SHORT = dict(max_cycles=12, convergence_tol=0.05, dt=0.08, init_noise=0.5)


# ------------------------------------------------------------------------------------------- tasks
def test_a_task_and_a_yaml_for_every_library_formation():
    assert {t.name.lower() for t in FormationTask} == set(FORMATION_NAMES) | {"custom"}
    defaults = {f: v for f, v in vars(FormationTaskConfig(formation="x")).items() if f != "formation"}
    for task in FormationTask:
        name = task.name.lower()
        text = yaml.safe_load((TASK_CONFIG_DIR / f"{name}.yaml").read_text())
        assert text["defaults"] == ["formation_config", "_self_"]  # (hydra checks it against the schema)
        loaded = task.get_from_yaml()
        assert {k: v for k, v in loaded.config.items() if k != "formation"} == defaults  # (train's defaults)
        f = resolve_formation(loaded.config["formation"])
        assert f.name.split(":")[0] == (name if name != "custom" else "random_3d")
        assert task_config_registry[f"formation/{name}"] is task  # (what benchmarl.run looks tasks up in)


def test_custom_names_a_random_or_a_json_formation(tmp_path):
    task = FormationTask.CUSTOM.get_task({"formation": "random_3d:7:123"})
    env = task.get_env_fun(2, False, 0, "cpu")()
    assert env.n_agents == 7 and env.vec_env.config.formation.dim == 3
    path = tmp_path / "f.json"
    resolve_formation("pentagon").to_json(path)
    env = FormationTask.CUSTOM.get_task({"formation": str(path)}).get_env_fun(2, False, 0, "cpu")()
    assert env.n_agents == 5
    # a random task takes another size or seed of its kind
    task = FormationTask.RANDOM_2D.get_task({"formation": "random_2d:5:9"})
    assert task.get_env_fun(1, False, 0, "cpu")().n_agents == 5


@pytest.mark.parametrize(
    "task,config,error,match",
    [
        ("HEXAGON", {"formation": "square"}, ValueError, r"formation/hexagon trains on hexagon.*formation/custom"),
        ("HEXAGON", {"colour": 1}, TypeError, r"unknown formation task config keys \['colour'\]"),
        ("CUSTOM", {}, ValueError, r"formation/custom needs a formation"),
        ("CUSTOM", {"formation": "random_2d:6:*"}, ValueError, r"is a family"),
        ("CUSTOM", {"formation": "nonagon"}, ValueError, r"unknown formation 'nonagon'"),
        ("RANDOM_2D", {"formation": "random_3d:6:1"}, ValueError, r"takes a random_2d:N\[:SEED\] formation"),
        ("HEXAGON", {"max_cycles": 0}, ValueError, r"max_cycles"),
        ("HEXAGON", {"env_options": {"dt": 0.1}}, ValueError, r"env_options must not repeat a task field \(dt\)"),
        ("HEXAGON", {"normalize_state": "yes"}, TypeError, r"normalize_state must be True or False"),
    ],
)
def test_bad_task_configs_are_refused_naming_the_value(task, config, error, match):
    with pytest.raises(error, match=match):
        FormationTask[task].get_task(config)


def test_continuous_actions_are_refused():
    task = FormationTask.TRIANGLE.get_from_yaml()
    assert task.supports_discrete_actions() and not task.supports_continuous_actions()
    with pytest.raises(ValueError, match="discrete actions"):
        task.get_env_fun(1, True, 0, "cpu")


def test_train_args_give_the_task_the_training_env():
    args = TrainArgs(
        backend="benchmarl",
        formations=("square",),
        env_options=("sensing_noise=0.01",),
        convergence_tol=0.02,
        features=INVARIANT_FEATURES[:3],
    )
    config = task_config_of(args)
    assert config["env_options"] == {"sensing_noise": 0.01} and config["features"] == list(INVARIANT_FEATURES[:3])
    env = FormationTask.SQUARE.get_task(config).get_env_fun(1, False, 0, "cpu")()
    assert env.vec_env.config.sensing_noise == 0.01 and env.vec_env.obs_size == 3


# ------------------------------------------------------------------------------------------- state
def _rollout(task_name: str, config: dict, copies: int = 6, steps: int = 60, seed: int = 0):
    task = FormationTask[task_name].get_task(config)
    base = task.get_env_fun(copies, False, seed, "cpu")()
    env = TransformedEnv(base, task.get_env_transforms(base)[0]) if config.get("normalize_state", True) else base
    torch.manual_seed(seed)
    return env, env.rollout(steps, RandomPolicy(env.full_action_spec), break_when_any_done=False)


@pytest.mark.parametrize(
    "task,config",
    [
        ("HEXAGON", {}),
        ("ICOSAHEDRON", {}),
        ("TRIANGLE_STRIP", {}),
        ("CUSTOM", {"formation": "random_3d:12:5"}),
        ("SQUARE", {"env_options": {"dynamics": "double"}}),
    ],
)
def test_the_normalised_state_is_order_one(task, config):
    _, raw = _rollout(task, {**config, "normalize_state": False})
    env, td = _rollout(task, config)
    s = td["next", "state"]
    # (the same seeds and random actions: the task's transform is StateNormalization of the same raw states)
    want = StateNormalization.of_env(env.base_env)._apply_transform(raw["next", "state"])
    torch.testing.assert_close(s, want, rtol=1e-6, atol=1e-6)
    rms = s.pow(2).mean(dim=(0, 1)).sqrt()
    assert torch.isfinite(s).all() and rms.max() < 3.0, rms
    assert rms.mean() > 0.05  # (not squashed to nothing either)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(3, 6),
    dim=st.sampled_from([2, 3]),
    scale=st.floats(0.05, 50),
    offset=st.floats(-100, 100),
    double=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_state_normalisation_ignores_translation_and_scale(n, dim, scale, offset, double, seed):
    """The same shape at any size and place gives the same normalised state: positions x c, inputs x c^3 and,
    with ``double=True``, velocities x c^2 (the double integrator's time unit is 1/L, so a speed is L^2)."""
    rng = np.random.default_rng(seed)
    p, u, v, t = rng.normal(size=(n, dim)), rng.normal(size=(n, dim)), rng.normal(size=(n, dim)), rng.uniform(0, 5)
    unit = StateNormalization(n, dim, 1.0, 5.0, double=double)
    scaled = StateNormalization(n, dim, scale, 5.0, double=double)

    def state(p, u, v):
        parts = [p.ravel(), u.ravel(), *([v.ravel()] if double else []), [t]]
        return torch.as_tensor(np.concatenate(parts), dtype=torch.float32)

    a = unit._apply_transform(state(p, u, v))
    b = scaled._apply_transform(state(scale * p + offset, scale**3 * u, scale**2 * v))
    # float32 rounds a position of size |offset| + scale |p| to 6e-8 of it; centring and dividing by the scale
    # leave about 3 such roundings of |offset| / scale + |p|; twice that here (the tanh only shrinks errors)
    atol = 1e-6 + 4e-7 * (abs(offset) / scale + np.abs(p).max())
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-6, atol=atol)


def test_state_normalisation_bounds_a_diverging_state():
    norm = StateNormalization(3, 2, 1.0, 5.0)
    x = torch.tensor([[1e30, -np.inf, np.nan, 0.0, 1.0, 2.0, np.inf, 3.0, -1e38, 4.0, 5.0, 6.0, 1.0]])
    y = norm._apply_transform(x)
    assert torch.isfinite(y).all() and y.abs().max() <= STATE_BOUND
    with pytest.raises(ValueError, match="state has 12 entries, expected 13"):
        norm._apply_transform(x[:, :12])


# ------------------------------------------------------------------------------------------- metrics
class _Recorder:
    def __init__(self):
        self.values = {}

    def record(self, key, value):
        self.values[key] = value


def test_log_info_gives_the_sb3_callbacks_numbers_under_its_names():
    """episode_log of a batch == the SB3 callback's trigger/ entries over the same ended episodes."""
    from experiments.training.sb3 import _episode_callback

    env, td = _rollout("SQUARE", SHORT, copies=8, steps=40, seed=3)
    log = env.base_env if hasattr(env, "base_env") else env
    got = FormationTask.SQUARE.get_task(SHORT).log_info(td)
    done = td["next", "done"][..., 0]
    ended = []
    for b, t in done.nonzero().tolist():
        m = {name: td["next", METRICS_KEY, name][b, t].numpy() for name in log.metric_names}
        m = {k: (None if v.ndim == 0 and math.isinf(v) else (v.tolist() if v.ndim else float(v))) for k, v in m.items()}
        ended.append((m, "square", 1.0))
    assert len(ended) == got["trigger/episodes"] > 0
    assert 0 < got["trigger/converged_fraction"] < 1  # (both kinds of episode end in this batch)
    cb = _episode_callback()
    cb.model = SimpleNamespace(logger=_Recorder())
    cb._episodes = ended
    cb._on_rollout_end()
    want = {k: v for k, v in cb.model.logger.values.items() if k.count("/") == 1}
    assert {f"trigger/{m}" for m in EPISODE_METRICS} <= set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-12), key


def test_log_info_of_a_batch_where_nothing_ended_is_empty():
    _, td = _rollout("HEXAGON", {}, copies=2, steps=5)
    assert episode_log(td) == {}


# ------------------------------------------------------------------------------------------- training
def _tiny(algorithm: str, out, **kw) -> TrainArgs:
    """A 2-iteration run: 4 copies x 25 steps per iteration (100 frames, 300 agent-steps on the triangle)."""
    return TrainArgs(
        backend="benchmarl",
        algorithm=algorithm,
        formations=("triangle",),
        timesteps=600,
        copies=4,
        n_steps=25,
        batch_size=60,
        n_epochs=2,
        net_arch=(16, 16),
        out=str(out),
        progress=False,
        verbose=0,
        **{**SHORT, "max_cycles": 20, **kw},
    )


def _greedy(experiment, obs: torch.Tensor) -> np.ndarray:
    """The experiment's own greedy actions for ``obs`` ``(N, n, k)`` (its deterministic action: the mode, or
    argmax Q without epsilon)."""
    policy = experiment.group_policies[GROUP]
    td = TensorDict({GROUP: TensorDict({"observation": obs}, batch_size=obs.shape[:2])}, batch_size=obs.shape[:1])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td)[GROUP, "action"].numpy()


def _check_round_trip(experiment, run_or_weights, n: int, k: int, seed: int = 0):
    """policy.npz's argmax (LearnedPolicy's rule: trigger iff logit 1 > logit 0) == the torch actor's greedy
    action on random observations, away from exact ties (float32 torch against float64 numpy)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn((500, n, k), generator=g) * 2
    if isinstance(run_or_weights, dict):
        layers = [(run_or_weights[f"W{j}"], run_or_weights[f"b{j}"]) for j in range(len(run_or_weights) // 2)]
        h = obs.numpy().astype(np.float64)
        for W, b in layers[:-1]:
            h = np.tanh(h @ W.T + b)
        z = h @ layers[-1][0].T + layers[-1][1]
    else:
        z = LearnedPolicy(run_or_weights).logits(obs.numpy())
    mine = (z[..., 1] > z[..., 0]).astype(np.int64)
    clear = np.abs(z[..., 1] - z[..., 0]) > 1e-5
    theirs = _greedy(experiment, obs)
    assert clear.mean() > 0.99 and (mine == 1).any() and (mine == 0).any()
    np.testing.assert_array_equal(mine[clear], theirs[clear])


@pytest.mark.parametrize("algorithm", ["mappo", "ippo", "qmix"])
def test_a_tiny_run_writes_the_run_folder_and_exports_its_actor(algorithm, tmp_path):
    out = tmp_path / "run"
    run, experiment = train_experiment(_tiny(algorithm, out))
    assert run == out and sorted(p.name for p in out.iterdir()) == [
        "checkpoint",
        "config.json",
        "policy.npz",
        "progress.csv",
    ]
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["backend"], cfg["algorithm"], cfg["exported"]) == ("benchmarl", algorithm, EXPORTED[algorithm])
    assert cfg["features"] == list(INVARIANT_FEATURES) and cfg["env_kwargs"][0]["observation"] == "invariant"
    assert cfg["args"]["algorithm"] == algorithm and cfg["timesteps"] == 600 and cfg["policy"]["hidden"] == [16, 16]
    assert list((out / "checkpoint" / cfg["benchmarl_experiment"] / "checkpoints").glob("checkpoint_*.pt"))
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert list(rows[0]) == list(CSV_FIELDS)
    assert [int(r["time/total_timesteps"]) for r in rows] == [300, 600]
    assert sum(int(r["trigger/episodes"]) for r in rows) > 0  # (20-step episodes end inside the run)
    assert all(math.isfinite(float(r["rollout/ep_rew_mean"])) for r in rows if int(r["trigger/episodes"]))
    _check_round_trip(experiment, out, 3, len(INVARIANT_FEATURES))


@pytest.mark.parametrize("algorithm", ["vdn", "iql", "masac", "isac"])
def test_every_other_algorithm_exports_its_greedy_actor(algorithm, tmp_path):
    experiment = experiment_of(_tiny(algorithm, tmp_path), tmp_path)
    weights = export_actor(experiment)
    assert [weights[f"W{j}"].shape for j in range(3)] == [(16, 6), (16, 16), (2, 16)]
    _check_round_trip(experiment, weights, 3, 6, seed=1)


def test_a_non_tanh_actor_is_not_exported(tmp_path):
    from benchmarl.models import MlpConfig

    experiment = experiment_of(_tiny("mappo", tmp_path), tmp_path)
    experiment.group_policies[GROUP].module[0].mlp._empty_net[1] = torch.nn.ReLU()
    with pytest.raises(TypeError, match=r"layer 1 is ReLU"):
        export_actor(experiment)
    assert MlpConfig  # (the hint names MlpConfig's fields)


def test_the_cli_trains_on_benchmarl_and_evaluate_scores_it_in_numpy(tmp_path):
    from formation_cli import main

    out = tmp_path / "cli"
    argv = ["train", "--backend", "benchmarl", "--algorithm", "mappo", "--formations", "triangle", "--timesteps"]
    argv += ["300", "--copies", "4", "--n-steps", "25", "--batch-size", "60", "--n-epochs", "1", "--net-arch", "8"]
    argv += ["--out", str(out), "--no-progress", "--verbose", "0"]
    assert main(argv) == 0
    evaluate = ["evaluate", "--policy", f"learned:{out}", "--formation", "triangle", "--episodes", "2", "--quiet"]
    assert main(evaluate) == 0


# ------------------------------------------------------------------------------------------- hydra
def test_benchmarl_run_finds_the_tasks_through_the_plugin(tmp_path):
    """``python -m benchmarl.run task=formation/<name>``, benchmarl unedited: the hydra plugin adds the configs."""
    overrides = [
        "task=formation/triangle",
        "algorithm=mappo",
        "task.max_cycles=20",
        "experiment.max_n_frames=100",
        "experiment.on_policy_collected_frames_per_batch=50",
        "experiment.on_policy_n_envs_per_worker=2",
        "experiment.on_policy_minibatch_size=25",
        "experiment.on_policy_n_minibatch_iters=1",
        "experiment.loggers=[csv]",
        "experiment.evaluation=false",
        "experiment.render=false",
        "experiment.create_json=false",
        "model.num_cells=[8]",
        "critic_model.num_cells=[8]",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarl.run", *overrides], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = yaml.safe_load((tmp_path / "hydra" / ".hydra" / "config.yaml").read_text())
    assert config["task"]["formation"] == "triangle" and config["task"]["max_cycles"] == 20
    folders = [p for p in (tmp_path / "hydra").iterdir() if p.name.startswith("mappo_triangle_mlp")]
    assert len(folders) == 1
    logged = {p.name for p in folders[0].rglob("*.csv")}
    assert "trigger_converged_fraction.csv" in logged  # (log_info reached BenchMARL's csv logger)


def test_neither_the_library_nor_another_hydra_app_imports_torch_through_this():
    """``import formation_env`` needs no torch; the plugin leaves a Hydra app that is not BenchMARL alone."""
    code = (
        "import sys, formation_env, formation_env.core\n"
        "from hydra._internal.config_search_path_impl import ConfigSearchPathImpl\n"
        "from hydra_plugins.formation_env_benchmarl import FormationEnvSearchPathPlugin\n"
        "path = ConfigSearchPathImpl()\n"
        "FormationEnvSearchPathPlugin().manipulate_search_path(path)\n"
        "assert not path.get_path(), path\n"
        "assert not {'torch', 'benchmarl', 'formation_env.benchmarl'} & set(sys.modules), 'imported'\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
