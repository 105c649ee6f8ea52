"""The package layout: one home per concern, and imports that only run downwards.

``formation_env`` (the library) imports nothing of ``baselines`` (the reference policies), ``experiments``
(what is run on them) or ``formation_cli`` (the command line); ``baselines`` nothing of the last two;
``experiments`` nothing of the command line; and no module imports, directly or through others, a
module that imports it back. The graph is read from the source with ``ast`` (every ``import`` statement,
also those inside functions), so an import that only runs on some path counts too.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: The packages, lowest first: each may import only those before it.
LAYERS = ("formation_env", "baselines", "experiments", "formation_cli")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYERS:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).with_suffix("")
            out[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = f
    return out


def _targets(module: str, path: Path, node, modules) -> set[str]:
    """The project modules an import statement in ``module`` names (``from X import name`` names ``X`` and,
    where ``X.name`` is a module, that too)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
            parts = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join(parts + ([node.module] if node.module else []))
        else:
            base = node.module or ""
        names = [base] + [f"{base}.{a.name}" for a in node.names]
    return {n for n in names if n in modules}


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps |= _targets(name, path, node, modules)
        graph[name] = deps - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each a list of modules."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_every_package_and_real_edges():
    """(So that an empty or broken graph cannot pass the tests below.)"""
    graph = import_graph()
    assert {m.split(".")[0] for m in graph} == set(LAYERS)
    assert "formation_env.core.simulator.loop" in graph["formation_env.core.simulator.single"]
    assert "experiments.training.args" in graph["experiments.training.rllib"]


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_back():
    assert cycles(import_graph()) == []


def test_imports_run_downwards_only():
    rank = {pkg: k for k, pkg in enumerate(LAYERS)}
    upward = sorted(
        (a, b) for a, deps in import_graph().items() for b in deps if rank[b.split(".")[0]] > rank[a.split(".")[0]]
    )
    assert upward == []


@pytest.mark.parametrize("kind", ["parallel", "aec", "gym", "vector", "simulate"])
def test_the_library_needs_no_matplotlib(kind):
    """matplotlib is the plot extra: with it unimportable, every env kind builds and steps, and the exact
    simulator runs; rendering then says which extra to install."""
    code = f"""
import sys
sys.modules["matplotlib"] = None  # (import matplotlib now raises ImportError)
import numpy as np
import formation_env
kind = {kind!r}
if kind == "parallel":
    env = formation_env.parallel_env()
    env.reset(seed=0)
    env.step({{a: 1 for a in env.agents}})
elif kind == "aec":
    env = formation_env.env()
    env.reset(seed=0)
    env.step(1)
elif kind == "gym":
    env = formation_env.FormationGymEnv()
    env.reset(seed=0)
    env.step(env.action_space.sample())
elif kind == "vector":
    from formation_env.vector import FormationVecEnv
    env = FormationVecEnv(3)
    env.reset(seed=0)
    env.step(np.ones((3, env.n_agents), dtype=np.int64))
else:
    formation_env.simulate("double_tetrahedron", horizon=0.5)
assert "matplotlib" not in [m for m in sys.modules if sys.modules[m] is not None]
if kind == "parallel":
    env = formation_env.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    try:
        env.render()
    except ImportError as e:
        assert "formation-env[plot]" in str(e), e
    else:
        raise AssertionError("render() without matplotlib did not raise")
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_the_engine_and_the_core_know_nothing_of_the_env_apis():
    """The numpy core and the engine under every env face import no Gymnasium, PettingZoo or SB3 (MPE2's
    layering: the world knows nothing of the API that wraps it)."""
    apis = ("gymnasium", "pettingzoo", "stable_baselines3", "ray", "torch", "matplotlib")
    offenders = []
    for name, path in _modules().items():
        if name.startswith("formation_env.core") or name in ("formation_env.engine", "formation_env.config"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    offenders += [(name, a.name) for a in node.names if a.name.split(".")[0] in apis]
                elif isinstance(node, ast.ImportFrom) and not node.level and node.module.split(".")[0] in apis:
                    offenders.append((name, node.module))
    assert offenders == []


def test_the_library_needs_no_torch_and_the_torchrl_face_names_its_extra():
    """torch is no core dependency: with torch and torchrl unimportable, ``import formation_env`` and the
    vector env work, and ``formation_env.torchrl`` (imported only on demand) says which extra to install."""
    code = """
import sys
for name in ("torch", "torchrl", "tensordict"):
    sys.modules[name] = None  # (import now raises ImportError)
import numpy as np
import formation_env
from formation_env.vector import FormationVecEnv
env = FormationVecEnv(2)
env.reset(seed=0)
env.step(np.ones((2, env.n_agents), dtype=np.int64))
env.reset_copies([1])
try:
    import formation_env.torchrl
except ImportError as e:
    assert "formation-env[torchrl]" in str(e) and "torch==2.13.0" in str(e), e
else:
    raise AssertionError("formation_env.torchrl imported without torch")
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
