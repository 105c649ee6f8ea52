"""Throughput and memory, measured side by side with the peers in one run.

Everything is reported as agent-steps per second (steps x agents stepped) and
as ratios against a peer measured in the same process, because absolute
numbers on a shared machine are noisy. Peers are measured only when installed
(the ``bench`` extra: mpe2, vmas; scipy for the simulator's reference).
"""

from __future__ import annotations

import os
import platform
import statistics
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

__all__ = ["run_benchmarks", "format_report"]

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
    from . import parallel_env

    env = parallel_env(formation=formation, max_cycles=_DICT_MAX_CYCLES, **kwargs)
    return _rate(_dict_env_stepper(env, env.possible_agents), env.formation.n, seconds)


def bench_vector_env(num_envs: int, formation="double_tetrahedron", seconds=1.0) -> float:
    from .vector import FormationVecEnv

    venv = FormationVecEnv(num_envs, formation=formation)
    venv.reset(seed=0)
    n = venv.n_agents
    block = np.random.default_rng(0).integers(0, 2, (_ACTION_BLOCK, num_envs, n))
    return _rate(lambda k: venv.step(block[k % _ACTION_BLOCK]), num_envs * n, seconds)


def bench_sb3_adapter(num_envs: int = 256, seconds=1.0) -> float | None:
    try:
        from .sb3 import SB3FormationVecEnv
    except ImportError:
        return None
    venv = SB3FormationVecEnv(num_envs)
    venv.reset()
    block = np.random.default_rng(0).integers(0, 2, (_ACTION_BLOCK, venv.num_envs))
    return _rate(lambda k: venv.step(block[k % _ACTION_BLOCK]), venv.num_envs, seconds)


def bench_mpe2(n_agents: int = 5, seconds=1.0) -> float | None:
    try:
        from mpe2 import simple_spread_v3
    except ImportError:
        return None
    env = simple_spread_v3.parallel_env(N=n_agents, max_cycles=_DICT_MAX_CYCLES)
    return _rate(_dict_env_stepper(env, env.possible_agents), n_agents, seconds)


def bench_vmas(num_envs: int = 1024, n_agents: int = 5, seconds=1.0) -> float | None:
    try:
        import torch
        import vmas
    except ImportError:
        return None
    torch.set_num_threads(1)
    env = vmas.make_env("navigation", num_envs=num_envs, device="cpu", continuous_actions=True,
                        n_agents=n_agents, seed=0)
    env.reset()
    gen = torch.Generator().manual_seed(0)
    block = [[torch.rand(num_envs, 2, generator=gen) * 2 - 1 for _ in range(n_agents)] for _ in range(16)]
    return _rate(lambda k: env.step(block[k % 16]), num_envs * n_agents, seconds)


def bench_simulate(horizon: float = 3.0, repeats: int = 5) -> dict:
    """The paper's distributed run: exact simulator against the solve_ivp reference."""
    from .core import simulate

    simulate("double_tetrahedron", "distributed", horizon)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = simulate("double_tetrahedron", "distributed", horizon)
        times.append(time.perf_counter() - t0)
    out = {"simulate_s": statistics.median(times), "simulate_events": int(sum(r.metrics["events_per_agent"]))}
    try:
        from .scipy_reference import simulate_scipy

        t0 = time.perf_counter()
        ev, _ = simulate_scipy("double_tetrahedron", "distributed", horizon)
        out["solve_ivp_s"] = time.perf_counter() - t0
        out["solve_ivp_events"] = int(sum(len(e) for e in ev))
    except ImportError:
        out["solve_ivp_s"] = out["solve_ivp_events"] = None
    return out


def bench_memory(num_envs: int = 1024) -> dict:
    """Peak traced bytes per copy: the vector env at ``num_envs`` and one parallel env."""
    from . import parallel_env
    from .vector import FormationVecEnv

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
    return None if a is None or b is None or b == 0 else a / b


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
        ("mpe2 simple_spread_v3 N=5", lambda: bench_mpe2(5, seconds)),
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
        "parallel_env n=5 / mpe2 N=5 (target >= 10)": _ratio(rates["parallel_env n=5"],
                                                              rates["mpe2 simple_spread_v3 N=5"]),
        "FormationVecEnv B=1024 / VMAS batch=1024 (target >= 30)": _ratio(
            rates["FormationVecEnv B=1024 n=5"], rates["VMAS navigation n=5 batch=1024 (CPU, 1 thread)"]),
        "solve_ivp time / simulate time (target >= 50)": _ratio(sim["solve_ivp_s"], sim["simulate_s"]),
    }
    return res


def _random_3d_20():
    from .core import make_formation

    return make_formation("random_3d", n=20, seed=0)


def format_report(res: dict) -> str:
    m = res["machine"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}", "",
             "| what | agent-steps/s |", "|---|---|"]
    for name, rate in res["agent_steps_per_s"].items():
        lines.append(f"| {name} | {'not installed' if rate is None else f'{rate:,.0f}'} |")
    s = res["simulate"]
    lines += ["", "| exact simulator, paper's distributed run, 3 s | time | events |", "|---|---|---|",
              f"| formation_env.simulate | {s['simulate_s'] * 1e3:.1f} ms | {s['simulate_events']} |"]
    if s["solve_ivp_s"] is not None:
        lines.append(f"| SciPy solve_ivp with event functions | {s['solve_ivp_s'] * 1e3:.0f} ms | {s['solve_ivp_events']} |")
    mem = res["memory"]
    lines += ["", f"memory: {mem['vector_bytes_per_copy'] / 1024:.1f} KiB per copy in FormationVecEnv(1024); "
                  f"{mem['parallel_env_bytes'] / 1024:.0f} KiB peak for one parallel_env (tracemalloc)", "",
              "| ratio | value |", "|---|---|"]
    for name, value in res["ratios"].items():
        lines.append(f"| {name} | {'n/a (peer not installed)' if value is None else f'{value:.1f}x'} |")
    return "\n".join(lines)
