"""A copied environment continues like the original and resets like a fresh one, for every kind.

Copying is how SuperSuit, SB3's ``SubprocVecEnv`` and RLlib move environments
to workers: every kind (parallel, AEC, the Gymnasium view, the vector env, the
SB3 adapters), copied by pickle, deepcopy or cloudpickle, before the first
reset or mid-episode, must give exactly what the never-copied twin gives, step
for step and across episode ends, and reset like a fresh env with the same seed.
"""

import copy
import multiprocessing
import pickle

import cloudpickle
import gymnasium
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_env
from formation_env import FormationGymEnv, parallel_env, split_observation
from formation_env.vector import FormationVecEnv

#: Short episodes, so a run of RUN_STEPS steps crosses several episode ends.
MAX_CYCLES = 6
RUN_STEPS = 15
#: Steps taken before a "mid_episode" copy.
BEFORE_COPY = 4
KW = dict(formation="triangle", init="perturbed", local_frames=True, max_cycles=MAX_CYCLES)
COPIES = 2  # vector kinds

COPIERS = {
    "deepcopy": copy.deepcopy,
    "pickle": lambda e: pickle.loads(pickle.dumps(e)),
    "cloudpickle": lambda e: cloudpickle.loads(cloudpickle.dumps(e)),
}


def _action(step: int, agent: int) -> int:
    """A fixed pattern of triggers and holds (varies by step and agent)."""
    return (step + agent) % 2 if step % 3 else 1


# ---------------------------------------------------------------- drivers
# Each kind: make(), reset(env, seed) -> record, step(env, i) -> record. A
# record is everything the env returns (observations, rewards, flags, infos);
# kinds without auto-reset are reset (unseeded, from their own generator) at
# an episode end, so the generator's state must be copied too.


class ParallelKind:
    make = staticmethod(lambda **kw: parallel_env(**KW, **kw))

    @staticmethod
    def reset(env, seed):
        return env.reset(seed=seed)

    @staticmethod
    def step(env, i):
        if not env.agents:
            return ("reset", env.reset())
        return env.step({a: _action(i, j) for j, a in enumerate(env.agents)})


class AECKind:
    make = staticmethod(lambda **kw: formation_env.env(**KW, **kw))

    @staticmethod
    def reset(env, seed):
        env.reset(seed=seed)
        return env.last()

    @staticmethod
    def step(env, i):
        if not env.agents:
            env.reset()
            return ("reset", env.last())
        out = []
        for j in range(len(env.agents)):  # one cycle: every agent acts once
            *_, term, trunc, _info = env.last()
            agent = env.agent_selection
            env.step(None if term or trunc else _action(i, j))
            out.append((agent, env.last() if env.agents else None))
        return out


class RawAECKind(AECKind):
    make = staticmethod(lambda **kw: formation_env.raw_env(**KW, **kw))


class GymKind:
    make = staticmethod(lambda **kw: FormationGymEnv(**KW, **kw))

    @staticmethod
    def reset(env, seed):
        env._done = False
        return env.reset(seed=seed)

    @staticmethod
    def step(env, i):
        if env._done:
            env._done = False
            return ("reset", env.reset())
        out = env.step(np.array([_action(i, j) for j in range(3)]))
        env._done = out[2] or out[3]
        return out


class GymMakeKind(GymKind):
    make = staticmethod(lambda **kw: gymnasium.make("formation_env/Formation-v0", **KW, **kw))


class VecKind:
    make = staticmethod(lambda **kw: FormationVecEnv(COPIES, **KW, **kw))

    @staticmethod
    def reset(env, seed):
        return env.reset(seed=seed)

    @staticmethod
    def step(env, i):
        return env.step(np.array([[_action(i + b, j) for j in range(3)] for b in range(COPIES)]))


def _sb3_make(**kw):
    from formation_env.sb3 import SB3FormationVecEnv

    return SB3FormationVecEnv(COPIES, **KW, **kw)


def _concat_make(**kw):
    from formation_env.sb3 import SB3ConcatVecEnv, SB3FormationVecEnv

    return SB3ConcatVecEnv([SB3FormationVecEnv(1, **KW, **kw), SB3FormationVecEnv(COPIES, **KW, **kw)])


class SB3Kind:
    make = staticmethod(_sb3_make)

    @staticmethod
    def reset(env, seed):
        env.seed(seed)
        return env.reset(), env.reset_infos

    @staticmethod
    def step(env, i):
        return env.step(np.array([_action(i, s) for s in range(env.num_envs)]))


class SB3ConcatKind(SB3Kind):
    make = staticmethod(_concat_make)


KINDS = {
    "parallel": ParallelKind,
    "aec": AECKind,
    "raw_aec": RawAECKind,
    "gym": GymKind,
    "gym_make": GymMakeKind,
    "vector": VecKind,
    "sb3": SB3Kind,
    "sb3_concat": SB3ConcatKind,
}
SB3_KINDS = {"sb3", "sb3_concat"}


def _kind(name):
    if name in SB3_KINDS:
        pytest.importorskip("stable_baselines3")
    return KINDS[name]


def _run(kind, env, steps, start=0):
    return [kind.step(env, start + i) for i in range(steps)]


@pytest.mark.parametrize("when", ["before_reset", "mid_episode"])
@pytest.mark.parametrize("how", COPIERS)
@pytest.mark.parametrize("name", KINDS)
def test_copy_continues_like_its_twin_and_resets_like_a_fresh_env(name, how, when):
    kind = _kind(name)
    env = kind.make()
    if when == "before_reset":
        twin = COPIERS[how](env)
        np.testing.assert_equal(kind.reset(twin, 3), kind.reset(env, 3))
    else:
        kind.reset(env, 3)
        _run(kind, env, BEFORE_COPY)
        twin = COPIERS[how](env)
    # The twin and the original agree step for step, across episode ends.
    ran = _run(kind, twin, RUN_STEPS, BEFORE_COPY)
    np.testing.assert_equal(ran, _run(kind, env, RUN_STEPS, BEFORE_COPY))
    # Reset with a seed: exactly like a fresh env.
    fresh = kind.make()
    first = kind.reset(twin, 7)
    np.testing.assert_equal(first, kind.reset(fresh, 7))
    moved = _run(kind, twin, RUN_STEPS)
    np.testing.assert_equal(moved, _run(kind, fresh, RUN_STEPS))
    assert repr(moved[0]) != repr(moved[MAX_CYCLES - 2])  # the records change: the agents really move


@pytest.mark.parametrize("how", COPIERS)
@pytest.mark.parametrize("observation", ["raw", "invariant"])
def test_parallel_env_copy_continues_on_other_formations(how, observation):
    kw = dict(formation="double_tetrahedron", init="perturbed", local_frames=True, observation=observation)
    env = parallel_env(**kw)
    env.reset(seed=3)
    for _ in range(5):
        env.step(dict.fromkeys(env.agents, 1))
    twin = COPIERS[how](env)
    for i in range(20):
        a = {agent: (i + j) % 2 for j, agent in enumerate(env.agents)}
        np.testing.assert_equal(twin.step(a), env.step(a))
    np.testing.assert_array_equal(twin.positions, env.positions)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), before=st.integers(0, 3 * MAX_CYCLES), how=st.sampled_from(sorted(COPIERS)))
def test_a_copy_at_any_step_continues_like_its_twin(seed, before, how):
    """For any seed and any copy point (start, mid-episode, at an episode end), the copy is the twin."""
    env = ParallelKind.make()
    env.reset(seed=seed)
    _run(ParallelKind, env, before)
    twin = COPIERS[how](env)
    np.testing.assert_equal(_run(ParallelKind, twin, RUN_STEPS, before), _run(ParallelKind, env, RUN_STEPS, before))


# --------------------------------------------------------------- rendering
RENDERED = {"parallel": ParallelKind, "aec": AECKind, "gym": GymKind, "vector": VecKind}


@pytest.mark.parametrize("how", COPIERS)
@pytest.mark.parametrize("name", RENDERED)
def test_copy_of_a_rendered_env_renders_the_same_frame(name, how):
    """The renderer's trail is copied; its matplotlib figure is rebuilt on the copy's first render."""
    kind = RENDERED[name]
    env = kind.make(render_mode="rgb_array")
    kind.reset(env, 0)
    _run(kind, env, 2)
    env.render()  # the figure exists when the copy is made
    twin = COPIERS[how](env)
    _run(kind, env, 1, 2)
    _run(kind, twin, 1, 2)
    frame = twin.render()
    assert frame.shape == (480, 480, 3)
    np.testing.assert_array_equal(frame, env.render())


# ---------------------------------------------------------------- SuperSuit
def test_supersuit_concat_path_moves_the_agents_toward_the_shape():
    """``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` copies the env (cloudpickle): the copies
    must replay a never-copied env with the same seed, and under the always-trigger policy (the law's
    sampled gradient descent) their distance errors fall."""
    ss = pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
    kw = dict(formation="triangle", init="perturbed", max_cycles=400)
    steps = 150
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(parallel_env(**kw)), 2, num_cpus=0, base_class="stable_baselines3"
    )
    obs, _ = venv.venv.reset(seed=5)  # the inner ConcatVecEnv seeds copy k with 5 + k
    twins = [parallel_env(**kw) for _ in range(2)]
    expected = [np.stack(list(t.reset(seed=5 + k)[0].values())) for k, t in enumerate(twins)]

    def worst(o):  # max_k |e_k| / d_k^2 over each copy, read from the observations
        parts = split_observation(o.reshape(2, 3, -1), "triangle")
        return (np.abs(parts["errors"]) / np.where(parts["mask"] > 0, parts["desired"] ** 2, 1.0)).max(axis=(1, 2))

    start = worst(obs)
    np.testing.assert_array_equal(obs, np.concatenate(expected))
    assert np.abs(split_observation(obs, "triangle")["offsets"]).min(axis=(1, 2)).max() > 0  # not at the origin
    for _ in range(steps):
        obs, *_ = venv.step(np.ones(6, dtype=np.int64))
        expected = [np.stack(list(t.step(dict.fromkeys(t.agents, 1))[0].values())) for t in twins]
        np.testing.assert_array_equal(obs, np.concatenate(expected))
    end = worst(obs)
    assert np.all(start > 1e-2) and np.all(end < start / 10), (start, end)


def test_supersuit_clones_share_one_generator_until_seeded():
    """Documented behaviour: SuperSuit's clones are exact copies, generators included, so unseeded resets
    (what ``PPO.learn`` does) give every clone the same start; seeding the inner env once separates them."""
    ss = pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(parallel_env(**KW)), 2, num_cpus=0, base_class="stable_baselines3"
    )
    obs = venv.reset()
    np.testing.assert_array_equal(obs[:3], obs[3:])
    venv.venv.reset(seed=0)
    obs = venv.reset()  # unseeded again, but from separate generators now
    assert not np.array_equal(obs[:3], obs[3:])


# ------------------------------------------------------- subprocess workers
GYM_ID_WITH_MODULE = "formation_env:formation_env/Formation-v0"


def _assert_workers_match_local_envs(venv, obs, kw: dict, first_seed: int) -> None:
    """Two worker envs (seeded first_seed + k) against two local ``FormationGymEnv``: same first observations,
    then the same observations and rewards for three always-trigger steps."""
    local = [FormationGymEnv(**kw) for _ in range(2)]
    np.testing.assert_array_equal(obs, np.stack([e.reset(seed=first_seed + k)[0] for k, e in enumerate(local)]))
    for _ in range(3):
        obs, rewards, *_ = venv.step(np.ones((2, 3), dtype=np.int8))
        expected = [e.step(np.ones(3, dtype=np.int8)) for e in local]
        np.testing.assert_array_equal(obs, np.stack([x[0] for x in expected]))
        np.testing.assert_array_equal(rewards, [x[1] for x in expected])


def test_make_vec_env_with_subprocesses_and_the_module_id():
    """``make_vec_env`` with ``SubprocVecEnv``: the id form that imports the package works in fresh workers.

    The workers come from a forkserver (or are spawned): a fork would inherit this process's
    registration and hide a missing one. The forkserver preloads SB3's worker module, so torch is
    imported once for both workers, not once each; it does not import formation_env.
    """
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    if "forkserver" in multiprocessing.get_all_start_methods():
        method = "forkserver"
        multiprocessing.get_context(method).set_forkserver_preload(["stable_baselines3.common.vec_env.subproc_vec_env"])
    else:
        method = "spawn"
    kw = dict(formation="triangle", init="perturbed", max_cycles=MAX_CYCLES)
    venv = make_vec_env(
        GYM_ID_WITH_MODULE,
        n_envs=2,
        seed=4,
        env_kwargs=kw,
        vec_env_cls=SubprocVecEnv,
        vec_env_kwargs=dict(start_method=method),
    )
    try:
        obs = venv.reset()
        _assert_workers_match_local_envs(venv, obs, kw, first_seed=4)
    finally:
        venv.close()


def test_gymnasium_async_vector_env_in_fresh_processes():
    """``gymnasium.make_vec(..., "async")`` sends the spec (entry point "formation_env.gym_env:...") to its
    workers, which import the package themselves: the plain id works there without a prefix."""
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    kw = dict(formation="triangle", init="perturbed", max_cycles=MAX_CYCLES)
    venv = gymnasium.make_vec(
        "formation_env/Formation-v0", num_envs=2, vectorization_mode="async", vector_kwargs={"context": method}, **kw
    )
    try:
        obs, _ = venv.reset(seed=4)
        _assert_workers_match_local_envs(venv, obs, kw, first_seed=4)
    finally:
        venv.close()


def test_plain_id_in_a_fresh_process_needs_the_module_prefix():
    """Gymnasium 1.x loads no plugin entry points: a fresh process that has not imported formation_env
    does not know the plain id, and the ``module:id`` form fixes that (what docs/environment.md tells users)."""
    import subprocess
    import sys

    code = (
        "import gymnasium\n"
        "try:\n    gymnasium.make('formation_env/Formation-v0')\nexcept gymnasium.error.Error as e:\n"
        "    print('plain:', type(e).__name__)\nelse:\n    print('plain: ok')\n"
        f"gymnasium.make({GYM_ID_WITH_MODULE!r}, formation='triangle').reset(seed=0)\nprint('module: ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "module: ok" in out
    assert "plain: NamespaceNotFound" in out or "plain: ok" in out  # "ok" once a plugin mechanism exists


# ------------------------------------------------------ copies inside one batch
# FormationVecEnv.copy_state(src, dst): copy dst becomes an exact copy of copy src of the same batch (or of
# another env's copy src), generator included, so the planner can play out alternatives in scratch copies.
COPY_KW = dict(formation="square", init="perturbed", local_frames=True, max_cycles=20)
COPY_DYNAMICS = {"single": {}, "double": dict(dynamics="double", init_velocity_noise=0.2)}
COPY_EFFECTS = {
    "no_effects": {},
    "sensing_noise": dict(sensing_noise=0.01),
    "actuation_delay": dict(actuation_delay=3),
    "event_dropout": dict(event_dropout=0.3),
    "shield_margin": dict(shield_margin=0.14),
}
#: Per-copy arrays that are not state: the engine's ``arange(B)`` index.
NOT_STATE = {"engine._all"}


def _objects(env) -> dict:
    """The objects whose attributes may hold per-copy arrays: the vector env, its engine, the delay line."""
    return {"env": env, "engine": env._engine, "delay": env._engine._delay}


def _per_copy_arrays(kw: dict) -> dict[str, int]:
    """``{"owner.attribute": batch axis}`` of every ndarray attribute whose shape follows the batch size,
    found afresh from two envs of 3 and 5 copies (whatever the engine's own list says)."""
    small, big = FormationVecEnv(3, **kw), FormationVecEnv(5, **kw)
    small.reset(seed=0)
    big.reset(seed=0)
    found = {}
    for owner, obj in _objects(small).items():
        other = _objects(big)[owner]
        for name, value in vars(obj).items():
            twin = vars(other).get(name)
            if isinstance(value, np.ndarray) and isinstance(twin, np.ndarray) and value.shape != twin.shape:
                axes = [k for k, (a, b) in enumerate(zip(value.shape, twin.shape)) if a != b]
                assert len(axes) == 1 and value.shape[axes[0]] == 3, (owner, name, value.shape, twin.shape)
                found[f"{owner}.{name}"] = axes[0]
    return found


def _copy_snapshot(env, b: int, arrays: dict[str, int]) -> dict:
    """Copy ``b``'s slice of every per-copy array and its generator's state."""
    objs = _objects(env)
    out = {
        key: np.take(getattr(objs[key.split(".")[0]], key.split(".")[1]), b, axis=ax).copy()
        for key, ax in arrays.items()
    }
    out["rng"] = env._engine.rngs[b].bit_generator.state
    return out


def _assert_same_copies(env, src: int, dst, arrays: dict[str, int]) -> None:
    ref = _copy_snapshot(env, src, arrays)
    for b in dst:
        np.testing.assert_equal(_copy_snapshot(env, b, arrays), ref, err_msg=f"copy {b} differs from copy {src}")


def _step_rows(out, b: int):
    """Copy ``b``'s row of everything ``FormationVecEnv.step`` returns."""
    obs, rewards, term, trunc, infos = out
    rows = {k: (v[b] if isinstance(v, (np.ndarray, list)) else v) for k, v in infos.items()}
    if not infos["done"][b]:  # (the final_* keys are there when any copy ended; their rows mean nothing else)
        rows = {k: v for k, v in rows.items() if not k.startswith("final_")}
    return obs[b], rewards[b], term[b], trunc[b], rows


def _row_record(env, out, b: int):
    return _step_rows(out, b), env.state()[b], env.metrics(b), env._engine.rngs[b].bit_generator.state


@pytest.mark.parametrize("effect", COPY_EFFECTS)
@pytest.mark.parametrize("dynamics", COPY_DYNAMICS)
def test_copy_state_makes_copies_indistinguishable(dynamics, effect):
    kw = {**COPY_KW, **COPY_DYNAMICS[dynamics], **COPY_EFFECTS[effect]}
    arrays = _per_copy_arrays(kw)
    engine_list = {f"engine.{k}" for k in FormationVecEnv(1, **kw)._engine._PER_COPY}
    # Every per-copy array is in the engine's list, the delay buffer, or the env's own two (a new one must be
    # added to copy_state); the listed ones not found here are None in this configuration.
    own = {"env._last_fired", "env._pending", "delay._buf"}
    assert set(arrays) - NOT_STATE <= engine_list | own, set(arrays) - NOT_STATE - engine_list - own
    env = FormationVecEnv(3, **kw)
    missing = {k for k in engine_list - set(arrays) if getattr(env._engine, k.split(".")[1]) is not None}
    assert not missing, missing
    del arrays["engine._all"]
    n = env.n_agents
    rng = np.random.default_rng(1)
    env.reset(seed=[21, 22, 23])
    for _ in range(7):
        env.step(rng.integers(0, 2, (3, n)))
    twin = copy.deepcopy(env)  # never copied into: copy 0 must go on exactly as there
    before = _copy_snapshot(env, 0, arrays)
    assert not np.array_equal(env.positions[0], env.positions[1])  # (the copy has something to change)
    env.copy_state(0, [1, 2])
    np.testing.assert_equal(_copy_snapshot(env, 0, arrays), before)  # src undisturbed
    _assert_same_copies(env, 0, [1, 2], arrays)
    assert env._engine.rngs[1] is not env._engine.rngs[0]  # independent generators in one state
    ends = 0
    for _ in range(45):
        a = np.repeat(rng.integers(0, 2, (1, n)), 3, axis=0)
        out = env.step(a)
        ref = _row_record(env, out, 0)
        for b in (1, 2):
            np.testing.assert_equal(_row_record(env, out, b), ref)
        np.testing.assert_equal(_step_rows(twin.step(a), 0), _step_rows(out, 0))
        ends += int(out[4]["done"][0])
    assert ends >= 2  # through episode ends: the copies' generators drew the same new starts
    _assert_same_copies(env, 0, [1, 2], arrays)


@pytest.mark.parametrize("effect", ["no_effects", "actuation_delay", "sensing_noise"])
def test_copy_state_from_another_env_continues_like_it(effect):
    """A copy taken from another env (stepped a different number of times: the delay lines' heads differ)
    continues exactly as the copy it was taken from."""
    kw = {**COPY_KW, **COPY_EFFECTS[effect]}
    rng = np.random.default_rng(2)
    home, scratch = FormationVecEnv(2, **kw), FormationVecEnv(4, **kw)
    home.reset(seed=5)
    scratch.reset(seed=50)
    for _ in range(4):
        home.step(rng.integers(0, 2, (2, 4)))
    for _ in range(6):
        scratch.step(rng.integers(0, 2, (4, 4)))
    scratch.copy_state(1, [0, 3], source=home)
    for _ in range(30):
        a = rng.integers(0, 2, (1, 4))
        ref = _row_record(home, home.step(np.repeat(a, 2, axis=0)), 1)
        out = scratch.step(np.repeat(a, 4, axis=0))
        for b in (0, 3):
            np.testing.assert_equal(_row_record(scratch, out, b), ref)


def test_copy_state_in_next_step_mode_copies_a_pending_reset():
    """Copied at the step an episode ended (its reset pending, as ``autoreset="next_step"`` does it) into copies
    in mid-episode, the copies reset at the next step like the original and go on identically."""
    kw = {**COPY_KW, **COPY_EFFECTS["event_dropout"]}
    home, scratch = (FormationVecEnv(3, autoreset="next_step", **kw) for _ in range(2))
    home.reset(seed=[1, 2, 3])
    scratch.reset(seed=[4, 5, 6])
    rng = np.random.default_rng(3)
    for _ in range(3):
        scratch.step(rng.integers(0, 2, (3, 4)))
    done = False
    while not done:
        done = bool(home.step(rng.integers(0, 2, (3, 4)))[4]["done"][0])
    assert home._pending[0] and not scratch._pending.any()
    scratch.copy_state(0, [1, 2], source=home)
    resets = 0
    for _ in range(30):
        a = np.repeat(rng.integers(0, 2, (1, 4)), 3, axis=0)
        out = home.step(a)
        resets += int(out[4]["autoreset"][0])
        ref = _row_record(home, out, 0)
        theirs = scratch.step(a)
        for b in (1, 2):
            np.testing.assert_equal(_row_record(scratch, theirs, b), ref)
    assert resets >= 2


def test_copy_state_refuses_bad_indices_and_sources():
    env = FormationVecEnv(3, **COPY_KW)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="src 3 is not a copy index"):
        env.copy_state(3, [1])
    with pytest.raises(ValueError, match="dst -1 is not a copy index"):
        env.copy_state(0, [1, -1])
    with pytest.raises(ValueError, match=r"dst \[1, 0\] contains src 0"):
        env.copy_state(0, [1, 0])
    with pytest.raises(ValueError, match="contains src 2"):
        env.copy_state(2, 2)
    with pytest.raises(TypeError, match="src must be an integer copy index, got True"):
        env.copy_state(True, [1])
    with pytest.raises(TypeError, match="dst must be an integer copy index, got 1.0"):
        env.copy_state(0, [1.0])
    with pytest.raises(TypeError, match="dst must be a copy index or a sequence"):
        env.copy_state(0, "12")
    with pytest.raises(ValueError, match="max_cycles=21"):
        env.copy_state(0, [1], source=FormationVecEnv(3, **{**COPY_KW, "max_cycles": 21}))
    with pytest.raises(TypeError, match="source must be a FormationVecEnv"):
        env.copy_state(0, [1], source=parallel_env(**COPY_KW))
    state = env.state()
    env.copy_state(0, [])  # nothing to copy
    np.testing.assert_array_equal(env.state(), state)


def _shielded_vec():
    from formation_env.vector import FormationVecEnv

    return FormationVecEnv(COPIES, shield_margin=0.14, **KW)


def _resampled():
    pytest.importorskip("stable_baselines3")
    from formation_env.sb3 import SB3ResampledVecEnv

    return SB3ResampledVecEnv("random_2d:4:*", 2, formation_seeds=(0, 999), seed=11, observation="invariant",
                              init="perturbed", max_cycles=MAX_CYCLES)  # fmt: skip


def _drive(env, steps):
    """``steps`` steps of a fixed action pattern: observations, rewards and ends, either kind of vector env."""
    out = []
    for t in range(steps):
        if hasattr(env, "step_async"):  # (an SB3 VecEnv: one action per slot)
            obs, rewards, dones, infos = env.step(np.array([_action(t, i) for i in range(env.num_envs)]))
            out.append((obs, rewards, dones, [sorted(i) for i in infos]))
        else:
            acts = np.array([[_action(t, i) for i in range(env.n_agents)]] * env.num_envs)
            obs, rewards, terms, truncs, infos = env.step(acts)
            out.append((obs, rewards, terms, truncs, infos["forced"]))
    return out


@pytest.mark.parametrize("how", COPIERS)
@pytest.mark.parametrize("make", [_shielded_vec, _resampled], ids=["shield_margin", "resampled"])
def test_a_copy_of_a_shielded_or_resampling_env_continues_like_its_original(make, how):
    """The shield's counters and flags and the resampled env's per-copy generators (its next formations) travel
    with a copy: mid-episode, the copy goes on step for step like the original, across episode ends (new
    formations, for the resampled env)."""
    env = make()
    if hasattr(env, "step_async"):
        env.seed(5)
        env.reset()
    else:
        env.reset(seed=5)
    _drive(env, BEFORE_COPY)
    twin = COPIERS[how](env)
    np.testing.assert_equal(_drive(twin, 3 * MAX_CYCLES), _drive(env, 3 * MAX_CYCLES))
