"""Throughput and memory, measured side by side with the peers in one run.

Everything is reported as agent-steps per second (steps x agents stepped) and
as ratios against a peer measured in the same process, because absolute
numbers on a shared machine are noisy. Peers are measured only when installed
(the ``bench`` extra: mpe2, vmas; scipy for the simulator's reference).
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import platform
import re
import statistics
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

__all__ = [
    "run_benchmarks",
    "format_report",
    "find_versioned_module",
    "run_scale",
    "format_scale",
    "run_options",
    "format_options",
    "OPTION_CONFIGS",
]

#: Random-action blocks are drawn once and cycled, so no benchmark times its RNG.
_ACTION_BLOCK = 256
#: Episode length for the dict-API environments (ours and mpe2 alike).
_DICT_MAX_CYCLES = 100


def _rate(step: Callable[[int], None], agents_per_step: int, seconds: float, repeats: int = 3) -> float:
    """Median agent-steps/s over ``repeats`` timed runs of at least ``seconds`` each."""
    for k in range(5):  # warm-up
        step(k)
    rates = []
    for _ in range(repeats):
        count, start = 0, time.perf_counter()
        while True:
            step(count)
            count += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds and count >= 5:
                break
        rates.append(count * agents_per_step / elapsed)
    return statistics.median(rates)


def _dict_env_stepper(env, agents, seed=0):
    """A ``step(k)`` for any PettingZoo parallel env with pre-drawn actions, resetting when done."""
    rng = np.random.default_rng(seed)
    spaces = [env.action_space(a) for a in agents]
    n_actions = [int(s.n) for s in spaces]
    block = [{a: int(rng.integers(n)) for a, n in zip(agents, n_actions)} for _ in range(_ACTION_BLOCK)]
    env.reset(seed=seed)

    def step(k):
        if not env.agents:
            env.reset()
        env.step({a: block[k % _ACTION_BLOCK][a] for a in env.agents})

    return step


def bench_parallel_env(formation="double_tetrahedron", seconds=1.0, **kwargs) -> float:
    from formation_env import parallel_env

    env = parallel_env(formation=formation, max_cycles=_DICT_MAX_CYCLES, **kwargs)
    return _rate(_dict_env_stepper(env, env.possible_agents), env.formation.n, seconds)


def bench_vector_env(num_envs: int, formation="double_tetrahedron", seconds=1.0, **kwargs) -> float:
    from formation_env.vector import FormationVecEnv

    venv = FormationVecEnv(num_envs, formation=formation, **kwargs)
    venv.reset(seed=0)
    n = venv.n_agents
    block = np.random.default_rng(0).integers(0, 2, (_ACTION_BLOCK, num_envs, n))
    return _rate(lambda k: venv.step(block[k % _ACTION_BLOCK]), num_envs * n, seconds)


def bench_sb3_adapter(num_envs: int = 256, seconds=1.0) -> float | None:
    try:
        from formation_env.sb3 import SB3FormationVecEnv
    except ModuleNotFoundError:
        return "not installed (stable-baselines3)"
    venv = SB3FormationVecEnv(num_envs)
    venv.reset()
    block = np.random.default_rng(0).integers(0, 2, (_ACTION_BLOCK, venv.num_envs))
    return _rate(lambda k: venv.step(block[k % _ACTION_BLOCK]), venv.num_envs, seconds)


def find_versioned_module(package: str, family: str):
    """The highest ``package.family_vN`` there is: ``(module, "family_vN")``, or ``(None, reason)``.

    The reason says "not installed" only when ``package`` itself is missing;
    an installed package without such a module, or one that fails to import,
    is reported with what went wrong (mpe2 1.2 renamed ``simple_spread_v3``
    to ``simple_spread_v4``; a fixed name would call the new mpe2 absent).
    """
    try:
        pkg = importlib.import_module(package)
    except ModuleNotFoundError as exc:
        if exc.name == package:
            return None, "not installed"
        return None, f"installed, but fails to load: {type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001 - any import failure is reported, not raised
        return None, f"installed, but fails to load: {type(exc).__name__}: {exc}"
    names = {m.name for m in pkgutil.iter_modules(getattr(pkg, "__path__", []) or [])} | set(dir(pkg))
    pattern = re.compile(rf"^{re.escape(family)}_v(\d+)$")
    versions = sorted(int(mt.group(1)) for mt in map(pattern.match, names) if mt)
    if not versions:
        return None, f"installed, but has no {family}_v* module"
    name = f"{family}_v{versions[-1]}"
    try:
        return importlib.import_module(f"{package}.{name}"), name
    except Exception as exc:  # noqa: BLE001
        return None, f"installed, but {name} fails to load: {type(exc).__name__}: {exc}"


def _mpe2_spread():
    return find_versioned_module("mpe2", "simple_spread")


def bench_mpe2(n_agents: int = 5, seconds=1.0):
    """Agent-steps/s of mpe2's highest ``simple_spread_v*``, or the reason it could not be measured."""
    module, name = _mpe2_spread()
    if module is None:
        return name
    try:
        env = module.parallel_env(N=n_agents, max_cycles=_DICT_MAX_CYCLES)
        return _rate(_dict_env_stepper(env, env.possible_agents), n_agents, seconds)
    except Exception as exc:  # noqa: BLE001
        return f"{name} fails to run: {type(exc).__name__}: {exc}"


def bench_vmas(num_envs: int = 1024, n_agents: int = 5, seconds=1.0) -> float | None:
    try:
        import torch
        import vmas
    except ModuleNotFoundError as exc:
        if exc.name in ("torch", "vmas"):
            return "not installed"
        return f"installed, but fails to load: {type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001
        return f"installed, but fails to load: {type(exc).__name__}: {exc}"
    torch.set_num_threads(1)
    env = vmas.make_env(
        "navigation", num_envs=num_envs, device="cpu", continuous_actions=True, n_agents=n_agents, seed=0
    )
    env.reset()
    gen = torch.Generator().manual_seed(0)
    block = [[torch.rand(num_envs, 2, generator=gen) * 2 - 1 for _ in range(n_agents)] for _ in range(16)]
    return _rate(lambda k: env.step(block[k % 16]), num_envs * n_agents, seconds)


def bench_simulate(horizon: float = 3.0, repeats: int = 5) -> dict:
    """The paper's distributed run: exact simulator against the solve_ivp reference."""
    from formation_env.core import simulate

    simulate("double_tetrahedron", "distributed", horizon)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = simulate("double_tetrahedron", "distributed", horizon)
        times.append(time.perf_counter() - t0)
    out = {"simulate_s": statistics.median(times), "simulate_events": int(sum(r.metrics["events_per_agent"]))}
    try:
        from experiments.paper.scipy_reference import simulate_scipy

        t0 = time.perf_counter()
        ev, _ = simulate_scipy("double_tetrahedron", "distributed", horizon)
        out["solve_ivp_s"] = time.perf_counter() - t0
        out["solve_ivp_events"] = int(sum(len(e) for e in ev))
    except ImportError:
        out["solve_ivp_s"] = out["solve_ivp_events"] = None
    return out


def bench_memory(num_envs: int = 1024) -> dict:
    """Peak traced bytes per copy: the vector env at ``num_envs`` and one parallel env."""
    from formation_env import parallel_env
    from formation_env.vector import FormationVecEnv

    tracemalloc.start()
    venv = FormationVecEnv(num_envs)
    venv.reset(seed=0)
    acts = np.ones((num_envs, venv.n_agents), dtype=np.int64)
    for _ in range(3):
        venv.step(acts)
    vec_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    del venv
    tracemalloc.start()
    env = parallel_env()
    env.reset(seed=0)
    for _ in range(3):
        env.step(dict.fromkeys(env.agents, 1))
    single_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"vector_bytes_per_copy": vec_peak / num_envs, "parallel_env_bytes": single_peak}


def _machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__}


def _ratio(a, b):
    """``a / b`` when both were measured (a peer's entry is its reason, a string, when it was not)."""
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or b == 0:
        return None
    return a / b


def _mpe2_label(n_agents: int) -> str:
    module, name = _mpe2_spread()
    return f"mpe2 {name if module is not None else 'simple_spread'} N={n_agents}"


def run_benchmarks(seconds: float = 1.0, progress: Callable[[str], None] | None = None) -> dict:
    """Every figure of the performance table, with ratios against the peers."""
    say = progress or (lambda msg: None)
    res: dict = {"machine": _machine(), "seconds_per_measurement": seconds}
    rates = {}
    steps = [
        ("parallel_env n=5", lambda: bench_parallel_env("double_tetrahedron", seconds)),
        ("parallel_env n=20", lambda: bench_parallel_env(_random_3d_20(), seconds)),
        ("FormationVecEnv B=1 n=5", lambda: bench_vector_env(1, seconds=seconds)),
        ("FormationVecEnv B=64 n=5", lambda: bench_vector_env(64, seconds=seconds)),
        ("FormationVecEnv B=1024 n=5", lambda: bench_vector_env(1024, seconds=seconds)),
        ("SB3 adapter B=256 n=5", lambda: bench_sb3_adapter(256, seconds)),
        (_mpe2_label(5), lambda: bench_mpe2(5, seconds)),
        ("VMAS navigation n=5 batch=1024 (CPU, 1 thread)", lambda: bench_vmas(1024, 5, seconds)),
    ]
    for name, fn in steps:
        say(f"measuring {name} ...")
        rates[name] = fn()
    res["agent_steps_per_s"] = rates
    say("measuring simulate vs solve_ivp ...")
    res["simulate"] = bench_simulate()
    say("measuring memory ...")
    res["memory"] = bench_memory()
    sim = res["simulate"]
    res["ratios"] = {
        "parallel_env n=5 / mpe2 N=5 (target >= 10)": _ratio(rates["parallel_env n=5"], rates[_mpe2_label(5)]),
        "FormationVecEnv B=1024 / VMAS batch=1024 (target >= 30)": _ratio(
            rates["FormationVecEnv B=1024 n=5"], rates["VMAS navigation n=5 batch=1024 (CPU, 1 thread)"]
        ),
        "solve_ivp time / simulate time (target >= 50)": _ratio(sim["solve_ivp_s"], sim["simulate_s"]),
    }
    return res


def _random_3d_20():
    from formation_env.core import make_formation

    return make_formation("random_3d", n=20, seed=0)


def format_report(res: dict) -> str:
    m = res["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}",
        "",
        "| what | agent-steps/s |",
        "|---|---|",
    ]
    for name, rate in res["agent_steps_per_s"].items():
        lines.append(f"| {name} | {rate if isinstance(rate, str) else f'{rate:,.0f}'} |")
    s = res["simulate"]
    lines += [
        "",
        "| exact simulator, paper's distributed run, 3 s | time | events |",
        "|---|---|---|",
        f"| formation_env.simulate | {s['simulate_s'] * 1e3:.1f} ms | {s['simulate_events']} |",
    ]
    if s["solve_ivp_s"] is not None:
        lines.append(
            f"| SciPy solve_ivp with event functions | {s['solve_ivp_s'] * 1e3:.0f} ms | {s['solve_ivp_events']} |"
        )
    mem = res["memory"]
    lines += [
        "",
        f"memory: {mem['vector_bytes_per_copy'] / 1024:.1f} KiB per copy in FormationVecEnv(1024); "
        f"{mem['parallel_env_bytes'] / 1024:.0f} KiB peak for one parallel_env (tracemalloc)",
        "",
        "| ratio | value |",
        "|---|---|",
    ]
    for name, value in res["ratios"].items():
        lines.append(f"| {name} | {'n/a (peer not measured, see above)' if value is None else f'{value:.1f}x'} |")
    return "\n".join(lines)


# ------------------------------------------------------------ formations at scale
#: Formation sizes of the scale section.
SCALE_SIZES = (10, 100, 1000)
#: Copies of the vector environment in the scale section.
SCALE_BATCH = 64
#: Perturbation of the starts in the scale section (relative to the mean
#: distance). With the default 0.3 at n = 1000 the *largest* relative error
#: over m ~ 3n edges exceeds divergence_bound on almost every draw, so starts
#: are shrunk to sit right at the bound (and diverge at once).
SCALE_INIT_NOISE = 0.05
#: Steps timed per environment measurement (median reported).
_SCALE_STEPS = 5


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_scale_one(dim: int, n: int, seed: int = 0) -> dict:
    """Build and validate ``random_{dim}d`` at n agents, then time one step of each environment kind."""
    from formation_env import parallel_env
    from formation_env.core import make_formation
    from formation_env.vector import FormationVecEnv

    name = f"random_{dim}d"
    t0 = time.perf_counter()
    f = make_formation(name, n=n, seed=seed)
    build = time.perf_counter() - t0
    out = {"formation": name, "dim": dim, "n": n, "m": f.m, "max_degree": int(f.graph.max_degree), "build_s": build}
    env = parallel_env(formation=f, init_noise=SCALE_INIT_NOISE)
    obs, _ = env.reset(seed=0)
    out["obs_size"] = int(np.asarray(next(iter(obs.values()))).size)
    actions = dict.fromkeys(env.agents, 1)
    env.step(actions)
    out["parallel_step_s"] = _median_time(lambda: env.step(actions), _SCALE_STEPS)
    tracemalloc.start()
    venv = FormationVecEnv(SCALE_BATCH, formation=f, init_noise=SCALE_INIT_NOISE)
    venv.reset(seed=0)
    acts = np.ones((SCALE_BATCH, f.n), dtype=np.int64)
    venv.step(acts)
    out["vector_peak_bytes"] = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    out["vector_step_s"] = _median_time(lambda: venv.step(acts), _SCALE_STEPS)
    graph = f.graph
    arrays = (graph.incidence, graph.offset_matrix, graph.neighbours, graph.neighbour_edges, graph.mask)
    out["graph_bytes"] = int(sum(a.nbytes for a in arrays if a is not None))
    return out


def bench_scale_peer(n: int):
    """One mpe2 ``simple_spread`` step at N = n agents (seconds), or the reason it was not measured."""
    module, name = _mpe2_spread()
    if module is None:
        return name
    try:
        env = module.parallel_env(N=n, max_cycles=10**6)
        step = _dict_env_stepper(env, env.possible_agents)
        step(0)
        return _median_time(lambda: step(1), _SCALE_STEPS)
    except Exception as exc:  # noqa: BLE001
        return f"{name} fails to run: {type(exc).__name__}: {exc}"


#: Largest N at which the peer is timed (mpe2's collision checks are O(N^2) per step).
SCALE_PEER_MAX_N = 100


def run_scale(sizes=SCALE_SIZES, dims=(2, 3), progress: Callable[[str], None] | None = None) -> dict:
    """The "formations at scale" section: build/validate and step times at each size, with the peer."""
    say = progress or (lambda msg: None)
    bench_scale_one(2, 4)  # warm-up: first imports and caches are not the formation's build time
    rows = []
    for n in sizes:
        for dim in dims:
            say(f"measuring random_{dim}d n={n} ...")
            rows.append(bench_scale_one(dim, n))
    peers = {}
    for n in sizes:
        if n <= SCALE_PEER_MAX_N:
            say(f"measuring the peer at N={n} ...")
            peers[n] = bench_scale_peer(n)
        else:
            peers[n] = f"not timed above N={SCALE_PEER_MAX_N}"
    module, name = _mpe2_spread()
    return {
        "machine": _machine(),
        "rows": rows,
        "peer": f"mpe2 {name}" if module is not None else "mpe2",
        "peer_step_s": peers,
        "batch": SCALE_BATCH,
        "init_noise": SCALE_INIT_NOISE,
    }


def format_scale(res: dict) -> str:
    m = res["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}",
        "",
        f"starts perturbed at init_noise={res['init_noise']}; step times are medians of {_SCALE_STEPS}",
        "",
        f"| formation | n | m | max degree | build + validate | parallel_env step | FormationVecEnv({res['batch']}) "
        f"step | per agent-step (vector) | obs size | graph arrays | vector env peak |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        per = r["vector_step_s"] / (res["batch"] * r["n"])
        lines.append(
            f"| {r['formation']} | {r['n']} | {r['m']} | {r['max_degree']} | {r['build_s'] * 1e3:,.1f} ms | "
            f"{r['parallel_step_s'] * 1e3:,.2f} ms | {r['vector_step_s'] * 1e3:,.2f} ms | {per * 1e9:,.0f} ns | "
            f"{r['obs_size']} | {r['graph_bytes'] / 2**20:,.2f} MiB | {r['vector_peak_bytes'] / 2**20:,.1f} MiB |"
        )
    lines += [
        "",
        f"| peer: {res['peer']} parallel env, one step | N | time "
        "| peer time / parallel_env step (ours, random_2d, same N) |",
        "|---|---|---|---|",
    ]
    ours = {r["n"]: r["parallel_step_s"] for r in res["rows"] if r["dim"] == 2}
    for n, t in res["peer_step_s"].items():
        if isinstance(t, str):
            lines.append(f"| {res['peer']} | {n} | {t} | n/a |")
        else:
            ratio = _ratio(t, ours.get(n))
            lines.append(f"| {res['peer']} | {n} | {t * 1e3:,.2f} ms | {'n/a' if ratio is None else f'{ratio:.2f}x'} |")
    return "\n".join(lines)


# ------------------------------------------------- dynamics and effects, their cost
#: The ``--section options`` rows: each argument of issue 10 alone, then all at once (values arbitrary
#: but active: the cost of an effect does not depend on its size).
OPTION_CONFIGS = {
    "paper (all off)": {},
    "sensing_noise=0.01": {"sensing_noise": 0.01},
    "actuation_delay=3": {"actuation_delay": 3},
    "event_dropout=0.2": {"event_dropout": 0.2},
    "input_bound=1": {"input_bound": 1.0},
    "dynamics=double": {"dynamics": "double"},
    "dynamics=double, relative damping": {"dynamics": "double", "damping_mode": "relative"},
    "all of the above (double, relative)": {
        "dynamics": "double",
        "damping_mode": "relative",
        "sensing_noise": 0.01,
        "actuation_delay": 3,
        "event_dropout": 0.2,
        "input_bound": 1.0,
    },
}


def run_options(num_envs: int = 256, seconds: float = 1.0, progress: Callable[[str], None] | None = None) -> dict:
    """Agent-steps/s of ``FormationVecEnv(num_envs)`` under random triggers with each option, and its ratio to the
    paper's configuration measured in the same run."""
    say = progress or (lambda msg: None)
    rates = {}
    for name, kw in OPTION_CONFIGS.items():
        say(f"measuring FormationVecEnv B={num_envs} with {name} ...")
        rates[name] = bench_vector_env(num_envs, seconds=seconds, **kw)
    base = rates["paper (all off)"]
    return {
        "machine": _machine(),
        "num_envs": num_envs,
        "agent_steps_per_s": rates,
        "relative_to_paper": {k: _ratio(v, base) for k, v in rates.items()},
    }


def format_options(res: dict) -> str:
    m = res["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}",
        "",
        f"| FormationVecEnv B={res['num_envs']} n=5, random triggers | agent-steps/s | relative to the paper's |",
        "|---|---|---|",
    ]
    for name, rate in res["agent_steps_per_s"].items():
        lines.append(f"| {name} | {rate:,.0f} | {res['relative_to_paper'][name]:.2f}x |")
    return "\n".join(lines)
