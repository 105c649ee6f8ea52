"""Learning to trigger: the new baselines, LearnedPolicy, training and evaluation."""

import json
import re
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import random_run_folder
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from baselines import (
    SHIPPED_MODEL,
    AlwaysTrigger,
    DescentTrigger,
    DistributedEventTrigger,
    LearnedPolicy,
    MarginTrigger,
    Shielded,
    ThresholdTrigger,
)
from baselines.rollout import run_batch
from baselines.specs import policy_from_spec
from experiments.evaluation.protocol import EvalArgs, env_kwargs_for, summarize
from formation_cli import main
from formation_env import parallel_env
from formation_env.core import INVARIANT_FEATURES

ROOT = Path(__file__).resolve().parents[2]
#: First held-out start of the training tests (and of examples/sb3_seeds.py): disjoint from training seeds and
#: from the README's evaluation seeds (10,000,000 on).
HELD_OUT_SEED = 3_000_000
#: The README's quick `formation-env train` line: the shipped recipe (TrainArgs' defaults) at 2 M steps, with a
#: larger divergence penalty (at the default 5 one seed in five diverged on a few starts; at 20 none did).
QUICK_RECIPE = dict(timesteps=2_000_000, divergence_penalty=20.0)


def _obs_after(env, steps, seed=0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        obs, *_ = env.step({a: int(rng.random() < 0.5) for a in env.agents})
        assert env.agents, "the episode ended early"
    return np.stack([obs[a] for a in env.possible_agents])


@pytest.fixture(scope="module")
def random_policy_dir(tmp_path_factory):
    return random_run_folder(tmp_path_factory.mktemp("random_policy"))


def test_threshold_rule_is_the_paper_rule_at_the_same_constant():
    env = parallel_env(local_frames=True, init="perturbed")
    gamma, a = 0.8, 0.6
    paper = DistributedEventTrigger(gamma, a).bind(env)
    thresh = ThresholdTrigger(np.sqrt(gamma * a * (2 - a))).bind(env)
    for seed in range(10):
        obs = _obs_after(env, 5 + seed, seed)
        np.testing.assert_array_equal(paper.act(obs), thresh.act(obs))
    with pytest.raises(ValueError, match="c must be greater than 0.0, got -1"):
        ThresholdTrigger(-1)


def test_descent_rule_fires_exactly_when_the_held_input_stops_descending():
    env = parallel_env(local_frames=True, init="perturbed")
    policy = DescentTrigger().bind(env)
    fired = checked = 0
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        for _ in range(60):  # hold: the inputs go stale until some stop descending
            o = np.stack([obs[a] for a in env.possible_agents])
            held = env.layout.split(o.astype(np.float64))["held_input"]
            expect = (held * -env.layout.gradient(o)).sum(-1) <= 0
            np.testing.assert_array_equal(policy.act(o), expect)
            fired, checked = fired + expect.sum(), checked + expect.size
            obs, *_ = env.step(dict.fromkeys(env.agents, 0))
            if not env.agents:
                break
    assert 0 < fired < checked  # both branches exercised


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    agent=st.integers(0, 4),
    which=st.sampled_from(["threshold", "descent", "learned", "margin", "shielded"]),
)
def test_new_local_policies_read_only_their_own_row(seed, agent, which, random_policy_dir):
    """Permute or corrupt the other rows: the agent's action does not change."""
    policy = {
        "threshold": ThresholdTrigger(1.2),
        "descent": DescentTrigger(),
        "learned": LearnedPolicy(random_policy_dir),
        "margin": MarginTrigger(0.14),
        "shielded": Shielded(LearnedPolicy(random_policy_dir)),
    }[which]
    env = parallel_env(local_frames=True, init="perturbed")
    policy.bind(env)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(7):
        obs, *_ = env.step({a: int(rng.random() < 0.5) for a in env.agents})
        # Some starts (e.g. seed 5890: max|e|/d^2 = 4.9) diverge within 7 random steps: nothing to observe.
        assume(env.agents)
    obs = np.stack([obs[a] for a in env.possible_agents])
    base = policy.act(obs)
    rng = np.random.default_rng(seed)
    scrambled = rng.standard_normal(obs.shape).astype(np.float32) * 5
    scrambled[agent] = obs[agent]
    assert policy.act(scrambled)[agent] == base[agent]
    perm = rng.permutation(len(obs))
    np.testing.assert_array_equal(policy.act(obs[perm]), base[perm])


def test_shipped_policy_reads_only_its_own_row_and_acts_the_same_on_raw_and_invariant_observations():
    policy = LearnedPolicy()
    kw = dict(init="perturbed", local_frames=True)
    raw, inv = parallel_env(**kw), parallel_env(observation="invariant", **kw)
    p_raw, p_inv = LearnedPolicy().bind(raw), policy.bind(inv)
    o_raw, _ = raw.reset(seed=3)
    o_inv, _ = inv.reset(seed=3)
    for _ in range(150):
        a_raw = p_raw.act(np.stack(list(o_raw.values())))
        a_inv = p_inv.act(np.stack(list(o_inv.values())))
        np.testing.assert_array_equal(a_raw, a_inv)
        o_raw, *_ = raw.step(dict(zip(raw.agents, a_raw.tolist())))
        o_inv, *_ = inv.step(dict(zip(inv.agents, a_inv.tolist())))
    with pytest.raises(ValueError, match="is not a run folder: config.json is missing"):
        LearnedPolicy(ROOT)


def test_paper_rules_refuse_invariant_observations():
    with pytest.raises(ValueError, match="reads raw observations"):
        DistributedEventTrigger().bind(parallel_env(observation="invariant"))


@pytest.mark.parametrize(
    "spec,cls,param",
    [
        ("paper", DistributedEventTrigger, None),
        ("distributed:0.5", DistributedEventTrigger, 0.5),
        ("threshold:1.3", ThresholdTrigger, 1.3),
        ("descent", DescentTrigger, None),
        ("always", AlwaysTrigger, None),
    ],
)
def test_policy_specs(spec, cls, param):
    p = policy_from_spec(spec)
    assert isinstance(p, cls) and p.name == spec
    if param is not None:
        assert p.rule.params.get("gamma", p.rule.params.get("c")) == param


@pytest.mark.parametrize(
    "spec,match",
    [
        ("paper:3", "takes no parameter"),
        ("descent:2", "takes no parameter"),
        ("threshold:x", "is not a number"),
        ("bogus", "unknown policy"),
        ("threshold:inf", "is not finite"),
        ("learned:", "ends with ':'"),
    ],
)
def test_bad_policy_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        policy_from_spec(spec)


def test_periodic_policy_refuses_a_period_below_dt():
    with pytest.raises(ValueError, match=r"period 0.005 s is shorter than the environment's dt = 0.01 s"):
        policy_from_spec("periodic:0.005").bind(parallel_env())
    policy_from_spec("periodic:0.01").bind(parallel_env())  # exactly every step is fine


def test_summary_intervals_and_paired_ratios_are_computed():
    kw = dict(init="perturbed", max_cycles=400, local_frames=True)
    seeds = range(50, 62)
    ref = run_batch(policy_from_spec("paper"), seeds, **kw)
    desc = run_batch(policy_from_spec("descent"), seeds, **kw)
    s_ref, s_desc = summarize(ref, ref), summarize(desc, ref)
    assert s_ref["ratio_events_to_convergence"] == {"mean": 1.0, "ci95": 0.0, "n": 12}
    for s in (s_ref, s_desc):
        assert s["events_to_convergence"]["ci95"] > 0 and s["convergence_time"]["ci95"] > 0
    assert s_desc["ratio_events_to_convergence"]["ci95"] > 0
    assert s_desc["events_to_convergence"]["mean"] != s_ref["events_to_convergence"]["mean"]
    # the batch runner's episodes are the parallel env's, seed for seed
    from baselines import run_episode

    single = run_episode(policy_from_spec("descent"), seed=53, **kw)
    assert single["events_per_agent"] == desc[3]["events_per_agent"]
    assert single["return"] == pytest.approx(desc[3]["return"], rel=1e-12)


def test_evaluate_json_has_every_metric_for_every_policy(capsys):
    policies = ["learned", "paper", "descent", "threshold:1.2", "periodic:0.03", "centralized", "modified"]
    args = ["evaluate", "--episodes", "6", "--max-cycles", "500", "--json", "-", "--quiet"]
    for p in policies:
        args += ["--policy", p]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["policy"] for r in report["results"]] == policies
    keys = {
        "converged_fraction",
        "diverged_fraction",
        "stays_converged_fraction",
        "events_to_convergence",
        "convergence_time",
        "events_per_agent",
        "return",
        "control_effort",
        "min_inter_event_time",
        "ratio_events_to_convergence",
        "ratio_convergence_time",
    }
    for r in report["results"]:
        assert keys <= set(r), r["policy"]
        for k in ("events_to_convergence", "convergence_time", "return", "control_effort"):
            assert r[k]["mean"] is not None and r[k]["ci95"] is not None, (r["policy"], k)
    cis = {r["policy"]: r["convergence_time"]["ci95"] for r in report["results"]}
    assert len(set(cis.values())) > 1 and all(v > 0 for v in cis.values())
    assert report["protocol"]["seeds"][0] >= 10_000_000


def test_evaluate_markdown_csv_and_plot(tmp_path, capsys):
    md, csv_, plots = tmp_path / "r.md", tmp_path / "r.csv", tmp_path / "plots"
    assert (
        main(
            [
                "evaluate",
                "--policy",
                "learned",
                "--policy",
                "descent",
                "--formation",
                "triangle",
                "--episodes",
                "4",
                "--max-cycles",
                "300",
                "--markdown",
                str(md),
                "--csv",
                str(csv_),
                "--plot",
                str(plots),
                "--quiet",
            ]
        )
        == 0
    )
    assert "| triangle | learned |" in md.read_text()
    assert csv_.read_text().splitlines()[0].startswith("policy,formation,horizon_s,episodes")
    import matplotlib.image

    for name in ("pareto_triangle.png", "episode_triangle_learned.png"):
        img = matplotlib.image.imread(plots / name)
        assert img.shape[0] > 300 and img.std() > 0.01  # drawn, not blank


def test_evaluate_default_horizon_lets_the_paper_converge():
    from experiments.evaluation.protocol import horizon_steps

    assert horizon_steps(EvalArgs(), "double_tetrahedron") == 1200  # 12 s: the paper's slowest start needs ~2.9 s
    assert horizon_steps(EvalArgs(), "hexagon") == 2700  # mean d_k^2 = 1.78 (unit sides): a slower shape, longer
    assert horizon_steps(EvalArgs(max_cycles=50), "hexagon") == 50


# ----------------------------------------------------------------- training (needs the train extra)
@pytest.fixture(autouse=False)
def sb3():
    return pytest.importorskip("stable_baselines3")


def _tiny_args(out, **kw):
    from experiments.training import TrainArgs

    base = dict(
        timesteps=6000,
        copies=4,
        n_steps=64,
        batch_size=640,
        n_epochs=2,
        net_arch=(16, 16),
        out=str(out),
        progress=False,
        verbose=0,
    )
    base.update(kw)
    return TrainArgs(**base)


def test_training_is_reproducible_and_writes_a_run_folder_evaluate_accepts(sb3, tmp_path, capsys):
    from experiments.training import train

    a = train(_tiny_args(tmp_path / "a", formations=("double_tetrahedron", "hexagon")))
    b = train(_tiny_args(tmp_path / "b", formations=("double_tetrahedron", "hexagon")))
    for name in ("model.zip", "policy.npz", "config.json", "progress.csv"):
        assert (a / name).is_file(), name
    wa, wb = np.load(a / "policy.npz"), np.load(b / "policy.npz")
    assert sorted(wa.files) == sorted(wb.files)
    for k in wa.files:
        np.testing.assert_array_equal(wa[k], wb[k])
    c = train(_tiny_args(tmp_path / "c", formations=("double_tetrahedron", "hexagon"), seed=1))
    assert not np.array_equal(np.load(c / "policy.npz")["W0"], wa["W0"])
    cfg = json.loads((a / "config.json").read_text())
    assert cfg["features"] == list(INVARIANT_FEATURES) and cfg["env_kwargs"][1]["formation"] == "hexagon"
    assert cfg["normalization"] is None and cfg["training_seeds"]["last"] < 1_000_000
    header = (a / "progress.csv").read_text().splitlines()[0].split(",")
    assert {
        "trigger/events_to_convergence",
        "trigger/convergence_time",
        "trigger/converged_fraction",
        "trigger/diverged_fraction",
    } <= set(header)
    assert (
        main(
            ["evaluate", "--policy", f"learned:{a}", "--episodes", "3", "--max-cycles", "300", "--json", "-", "--quiet"]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["results"][0]["policy"] == f"learned:{a}"


def test_numpy_actor_equals_sb3_deterministic_predict(sb3, tmp_path):
    from stable_baselines3 import PPO

    from experiments.training import train

    run = train(_tiny_args(tmp_path / "r"))
    model = PPO.load(run / "model.zip", device="cpu")
    env = parallel_env(observation="invariant", init="perturbed", local_frames=True)
    policy = LearnedPolicy(run).bind(env)
    rng = np.random.default_rng(0)
    obs = rng.uniform(
        env.observation_space("agent_0").low, env.observation_space("agent_0").high, size=(500, len(INVARIANT_FEATURES))
    ).astype(np.float32)
    sb3_actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(policy.logits(obs.astype(np.float64)).argmax(-1), sb3_actions)
    # what numpy does not compute is refused, not exported wrong
    import torch

    from experiments.training import export_actor
    from formation_env.sb3 import SB3FormationVecEnv

    relu = PPO(
        "MlpPolicy",
        SB3FormationVecEnv(1, observation="invariant"),
        device="cpu",
        policy_kwargs=dict(activation_fn=torch.nn.ReLU),
    )
    with pytest.raises(TypeError, match="layer 1 is ReLU"):
        export_actor(relu)


def _learned_against_paper(run, starts=20) -> dict:
    """What a run folder's policy learned, on held-out starts (seeds from 3,000,000, disjoint from training) by the
    evaluation protocol (12 s, no termination at convergence), with ratios paired per start against the paper's."""
    kw = env_kwargs_for(EvalArgs(), "double_tetrahedron")
    seeds = range(HELD_OUT_SEED, HELD_OUT_SEED + starts)
    return summarize(
        run_batch(LearnedPolicy(run), seeds, **kw), reference=run_batch(DistributedEventTrigger(), seeds, **kw)
    )


def _assert_learned_the_recipe(s: dict) -> None:
    """The promise of the 2 M-step recipes (the README's quick line, docs/sb3.md's block), not one seed's outcome:
    converged on all but at most one start in 20 (every one of five seeds converged on 100 of 100 here, and two
    seeds retrained under other CPU kernels too; the one-start slack is for a start near a roundoff-sensitive edge
    on another machine), with at most 0.9x the paper's events to convergence (paired per start; the five seeds gave
    0.684-0.757x on 100 starts and the retrained two 0.749 and 0.761x, docs/learning/experiments.md: 0.9 is well
    clear of them)."""
    assert s["converged_fraction"] >= 0.95, s["converged_fraction"]
    assert s["ratio_events_to_convergence"]["mean"] <= 0.9, s


@pytest.fixture(scope="module")
def sb3_block_run(tmp_path_factory):
    """docs/sb3.md's SB3 block, run verbatim (as examples/sb3_seeds.py runs it) for the seed it names: one 2 M-step
    training shared by the tests below. The quick recipe (`formation-env train --timesteps 2000000`) trains the
    same weights bit for bit (test_the_quick_recipe_trains_the_sb3_blocks_policy_bit_for_bit), so this one run
    stands for both."""
    pytest.importorskip("stable_baselines3")
    seeds_script = runpy.run_path(str(ROOT / "examples" / "sb3_seeds.py"))
    block = seeds_script["sb3_block"]()
    seed = int(re.search(r"\bseed=(\d+)", block).group(1))
    out = tmp_path_factory.mktemp("sb3_block") / "run"
    seeds_script["train_seed"](block, seed, out)
    return out


def test_training_learns_to_trigger_less_than_it_started(sb3, tmp_path, sb3_block_run):
    """Something is learned: at initialisation the policy mostly fails to converge; after the quick recipe (the README's
    `formation-env train --timesteps 2000000 ...` line, the same training as docs/sb3.md's block) it converges, with
    fewer events to convergence than the paper's trigger (see _assert_learned_the_recipe for the margins)."""
    from stable_baselines3 import PPO

    from experiments.training import export_actor
    from formation_env.sb3 import SB3FormationVecEnv

    untrained = PPO(
        "MlpPolicy",
        SB3FormationVecEnv(2, observation="invariant"),
        seed=0,
        policy_kwargs=dict(net_arch=[128, 128]),
        device="cpu",
    )
    u = tmp_path / "u"
    u.mkdir()
    np.savez(u / "policy.npz", **export_actor(untrained))
    (u / "config.json").write_text(json.dumps({"features": list(INVARIANT_FEATURES)}))
    assert _learned_against_paper(u)["converged_fraction"] < 0.5  # at initialisation it mostly fails
    _assert_learned_the_recipe(_learned_against_paper(sb3_block_run))


def test_the_quick_recipe_trains_the_sb3_blocks_policy_bit_for_bit(sb3, tmp_path):
    """`formation-env train`'s quick recipe and docs/sb3.md's SB3 block are one training: on two PPO iterations
    (20,480 agent-steps) they give the same weights bit for bit, so the 2 M-step check of the block covers both."""
    from experiments.training import TrainArgs, train

    seeds_script = runpy.run_path(str(ROOT / "examples" / "sb3_seeds.py"))
    block = seeds_script["sb3_block"]()
    budget = re.search(r"\.learn\(([\d_]+)\)", block)
    assert budget and int(budget.group(1)) == QUICK_RECIPE["timesteps"]
    seed = int(re.search(r"\bseed=(\d+)", block).group(1))
    short = 2 * 128 * 80  # two rollouts of n_steps 128 over 80 slots
    seeds_script["train_seed"](block.replace(budget.group(0), f".learn({short})"), seed, tmp_path / "block")
    train(
        TrainArgs(
            **{**QUICK_RECIPE, "timesteps": short}, seed=seed, out=str(tmp_path / "cli"), progress=False, verbose=0
        )
    )
    with np.load(tmp_path / "block" / "policy.npz") as a, np.load(tmp_path / "cli" / "policy.npz") as b:
        assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)


def test_the_quick_recipe_is_the_readmes():
    """The README's quick `formation-env train` line has QUICK_RECIPE's flags (what the tests train)."""
    line = next(ln for ln in (ROOT / "README.md").read_text().splitlines() if "--out runs/quick" in ln)
    for name, value in QUICK_RECIPE.items():
        flag = "--" + name.replace("_", "-")
        text = (
            " ".join(map(str, value))
            if isinstance(value, tuple)
            else f"{value:g}"
            if isinstance(value, float)
            else str(value)
        )
        assert f"{flag} {text}" in line, (flag, text, line)


def test_example_script_trains_on_a_tiny_budget(sb3, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["train_ppo.py", "--timesteps", "4000", "--out", str(tmp_path / "ex")])
    runpy.run_path(str(ROOT / "examples" / "train_ppo.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "events to convergence" in out and (tmp_path / "ex" / "policy.npz").is_file()


def test_shipped_model_is_small_and_documented():
    shipped = [f for f in SHIPPED_MODEL.iterdir() if f.suffix in (".json", ".npz", ".zip", ".md")]  # (logs: ignored)
    assert {f.name for f in shipped} == {"config.json", "policy.npz", "model.zip", "README.md"}
    assert sum(f.stat().st_size for f in shipped) < 1_000_000
    cfg = json.loads((SHIPPED_MODEL / "config.json").read_text())
    # (its wall time is recorded, not bounded: it depends on the machine and its load, which a test cannot know)
    assert cfg["wall_time_s"] > 0 and cfg["features"] == list(INVARIANT_FEATURES)
    assert cfg["training_seeds"]["last"] < 1_000_000  # disjoint from the evaluation seeds
    # the shipped run is the median of the README's five training seeds (see its README.md)
    assert cfg["args"]["seed"] == 3 and cfg["args"]["timesteps"] == 15_000_000


def test_train_cli_builds_its_flags_from_the_dataclass(sb3, tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            [
                "train",
                "--formations",
                "triangle",
                "tetrahedron",
                "--timesteps",
                "3000",
                "--copies",
                "2",
                "--n-steps",
                "32",
                "--batch-size",
                "64",
                "--net-arch",
                "8",
                "--no-progress",
                "--no-local-frames",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["args"]["formations"] == ["triangle", "tetrahedron"] and cfg["args"]["net_arch"] == [8]
    assert cfg["args"]["local_frames"] is False and cfg["env_kwargs"][0]["local_frames"] is False
    assert "train: triangle (n=3, 2-D), tetrahedron (n=4, 3-D)" in capsys.readouterr().out
    assert main(["train", "--timesteps", "0", "--out", str(out)]) == 2
    assert "timesteps must be a positive integer, got 0" in capsys.readouterr().err


def test_sb3_block_trains_a_policy_that_converges(sb3, sb3_block_run):
    """docs/sb3.md's SB3 block, run verbatim (as examples/sb3_seeds.py runs it), gives a policy that converges and
    beats the paper on events, for whichever seed the block names."""
    _assert_learned_the_recipe(_learned_against_paper(sb3_block_run))


def test_sb3_seeds_script_runs_the_block_with_each_seed_and_fills_the_page(tmp_path):
    """examples/sb3_seeds.py reads the one SB3 block of docs/sb3.md (the README has none: it links there) and writes
    its table between the page's markers, leaving the rest of the page as it was."""
    seeds_script = runpy.run_path(str(ROOT / "examples" / "sb3_seeds.py"))
    block = seeds_script["sb3_block"]()
    assert "seed=7," in seeds_script["with_seed"](block, 7) and block.count("seed=") == 1
    assert seeds_script["block_env_kwargs"](block)["observation"] == "invariant"
    with pytest.raises(ValueError, match="exactly one seed=<int>, found 0"):
        seeds_script["with_seed"]("PPO()", 1)
    assert seeds_script["PAGE"] == ROOT / "docs" / "sb3.md"
    page = seeds_script["PAGE"].read_text()
    begin, end = seeds_script["BEGIN"], seeds_script["END"]
    assert page.count(begin) == 1 and page.index(begin) < page.index(end)
    # the table the markers hold is the one the script's table() writes (a header row of seeds)
    assert page[page.index(begin) : page.index(end)].count("| seed | converged |") == 1
    with pytest.raises(ValueError, match="found 0"):  # one copy of the block: the page's, none in the README
        seeds_script["sb3_block"](ROOT / "README.md")
    copy = tmp_path / "sb3.md"
    copy.write_text(page)
    seeds_script["write_table"]("| new table |", copy)
    text = copy.read_text()
    assert f"{begin}\n| new table |\n{end}" in text and text.replace(
        text[text.index(begin) : text.index(end)], ""
    ) == page.replace(page[page.index(begin) : page.index(end)], "")


def test_training_and_evaluation_take_environment_options_beyond_the_paper(sb3, tmp_path, capsys):
    """--env-options reach the training copies (same seed, different weights than without them), are recorded
    in config.json, and evaluate runs every policy under the same options."""
    from experiments.training import TrainArgs, env_kwargs_of

    out = tmp_path / "double"
    flags = [
        "train",
        "--formations",
        "square",
        "--timesteps",
        "3000",
        "--copies",
        "2",
        "--n-steps",
        "32",
        "--batch-size",
        "64",
        "--net-arch",
        "8",
        "--no-progress",
    ]
    assert main([*flags, "--env-options", "dynamics=double", "sensing_noise=0.001", "--out", str(out)]) == 0
    assert main([*flags, "--out", str(tmp_path / "plain")]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env_kwargs"][0]["dynamics"] == "double" and cfg["env_kwargs"][0]["sensing_noise"] == 0.001
    assert not np.array_equal(np.load(out / "policy.npz")["W0"], np.load(tmp_path / "plain" / "policy.npz")["W0"])
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate",
                "--policy",
                f"learned:{out}",
                "--policy",
                "paper",
                "--formation",
                "square",
                "--episodes",
                "2",
                "--env-option",
                "dynamics=double",
                "--json",
                "-",
                "--quiet",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["protocol"]["env_options"] == {"dynamics": "double"}
    assert (
        env_kwargs_of(TrainArgs(terminate_on_convergence=False, divergence_penalty=50.0), "square")[
            "terminate_on_convergence"
        ]
        is False
    )
    with pytest.raises(ValueError, match="did you mean 'event_dropout'"):
        TrainArgs(env_options=("event_dropot=0.1",))
    with pytest.raises(ValueError, match="KEY=VALUE"):
        TrainArgs(env_options=("dynamics",))
    with pytest.raises(ValueError, match="event_dropout must be a probability"):
        TrainArgs(env_options=("event_dropout=1",))


@pytest.mark.parametrize("error_weight", [0.0, 3000.0])
@pytest.mark.parametrize("tol", [1e-3, 0.0026])
def test_the_reward_and_tolerance_options_reach_every_training_copy(error_weight, tol):
    """--error-weight and --convergence-tol (what training under sensing noise needs) are the training
    environments' own, for every part of the training, and a run's config records them."""
    from experiments.training import TrainArgs, env_kwargs_of, recorded_args

    args = TrainArgs(formations=("double_tetrahedron", "hexagon"), error_weight=error_weight, convergence_tol=tol)
    for spec in args.formations:
        kw = env_kwargs_of(args, spec)
        assert (kw["error_weight"], kw["convergence_tol"]) == (error_weight, tol)
    assert recorded_args(args)["error_weight"] == error_weight
    assert recorded_args(args)["convergence_tol"] == tol


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(error_weight=-1.0), "error_weight"),
        (dict(error_weight=float("nan")), "error_weight"),
        (dict(convergence_tol=0.0), "convergence_tol"),
        (dict(convergence_tol=20.0), "divergence_bound"),  # (a tolerance above the divergence bound)
    ],
)
def test_bad_reward_or_tolerance_is_refused_at_construction(kwargs, match):
    from experiments.training import TrainArgs

    with pytest.raises(ValueError, match=match):
        TrainArgs(**kwargs)


def test_the_shipped_noise_model_is_small_documented_and_named_by_its_spec():
    """baselines/models/ppo_trigger_noise: the run folder of the noise recipe (docs/learning/noise.md), read by
    the spec ``learned-noise``, trained with the noise, the tolerance and the error cost its README names."""
    from baselines.learned import SHIPPED_NOISE_MODEL
    from baselines.specs import policy_from_spec

    shipped = [f for f in SHIPPED_NOISE_MODEL.iterdir() if f.suffix in (".json", ".npz", ".zip", ".md")]
    assert {f.name for f in shipped} == {"config.json", "policy.npz", "model.zip", "README.md"}
    assert sum(f.stat().st_size for f in shipped) < 1_000_000
    cfg = json.loads((SHIPPED_NOISE_MODEL / "config.json").read_text())
    (kw,) = cfg["env_kwargs"]
    assert kw["sensing_noise"] == 0.002 and kw["terminate_on_convergence"] is False
    assert (kw["convergence_tol"], kw["error_weight"]) == (0.0026, 10000.0)
    assert cfg["training_seeds"]["last"] < 1_000_000  # disjoint from the selection and evaluation seeds
    readme = (SHIPPED_NOISE_MODEL / "README.md").read_text()
    assert f"--seed {cfg['args']['seed']} " in readme and "--error-weight 10000" in readme
    policy = policy_from_spec("learned-noise")
    assert policy.name == "learned-noise" and policy.path == SHIPPED_NOISE_MODEL
    assert "log_error_over_floor" in policy.feature_names
    with pytest.raises(ValueError, match="takes no parameter"):
        policy_from_spec("learned-noise:3")


def test_init_from_starts_from_the_runs_weights_and_records_them(sb3, tmp_path):
    """--init-from loads a run's policy before training: the fine-tuned run moved from the start (it trained
    after the load) and stayed near it, where a fresh run of the same seed is far; config.json records the
    start's weights by hash and the union of both runs' training seeds."""
    import hashlib

    from experiments.training import train

    start = train(_tiny_args(tmp_path / "start", seed=7))
    tuned = train(_tiny_args(tmp_path / "tuned", init_from=str(start)))
    fresh = train(_tiny_args(tmp_path / "fresh"))
    ws, wt, wf = (np.load(p / "policy.npz") for p in (start, tuned, fresh))
    moved = sum(float(np.abs(wt[k] - ws[k]).sum()) for k in ws.files)
    apart = sum(float(np.abs(wf[k] - ws[k]).sum()) for k in ws.files)
    assert 0 < moved < 0.2 * apart, (moved, apart)
    config = json.loads((tuned / "config.json").read_text())
    assert config["args"]["init_from"] == str(start)
    record = config["init_from"]
    assert record["model_sha256"] == hashlib.sha256((start / "model.zip").read_bytes()).hexdigest()
    assert record["training_seeds"] == json.loads((start / "config.json").read_text())["training_seeds"]
    assert config["training_seeds"] == {"first": 0, "last": 7 + 4 - 1}  # (seeds 0-3 here, 7-10 for the start)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(init_from="no/such/run"), "not an sb3 run folder"),
        (dict(init_from="baselines/models/ppo_trigger", net_arch=(64, 64)), "hidden layers"),
        (
            dict(init_from="baselines/models/ppo_trigger", features=("descent_cosine", "log_local_error")),
            "reads features",
        ),
        (dict(init_from="baselines/models/ppo_trigger", backend="benchmarl"), "backend=.sb3. only"),
        (dict(init_from=3), "a string"),
        (dict(init_from="baselines/models"), "moved or removed"),
        (dict(init_from="baselines/models/ppo_trigger", out="baselines/models/ppo_trigger"), "this run writes"),
    ],
)
def test_bad_init_from_is_refused_at_construction(kwargs, match):
    from experiments.training import TrainArgs

    with pytest.raises((TypeError, ValueError), match=match):
        TrainArgs(**kwargs)


def test_conditions_give_one_part_per_formation_and_condition_with_its_overrides():
    from experiments.training import TrainArgs, env_kwargs_of
    from experiments.training.args import training_parts

    low, high = "sensing_noise=0.0002 error_weight=100000", "sensing_noise=0.02 error_weight=1000 convergence_tol=0.026"
    args = TrainArgs(formations=("double_tetrahedron", "hexagon"), conditions=(low, high), error_weight=5.0)
    assert training_parts(args) == [
        ("double_tetrahedron", low), ("double_tetrahedron", high), ("hexagon", low), ("hexagon", high)
    ]  # fmt: skip
    kw = env_kwargs_of(args, "hexagon", high)
    assert (kw["sensing_noise"], kw["error_weight"], kw["convergence_tol"]) == (0.02, 1000.0, 0.026)
    assert env_kwargs_of(args, "hexagon")["error_weight"] == 5.0  # (no condition: the run's own)
    assert training_parts(TrainArgs()) == [("double_tetrahedron", "")]


@pytest.mark.parametrize(
    "conditions, match",
    [
        (("sensing_noise",), "not KEY=VALUE"),
        (("noise=0.1",), "unknown environment option"),
        (("sensing_noise=0.1 sensing_noise=0.2",), "twice"),
        (("error_weight=lots",), "must be a number"),
        (("sensing_noise=-1",), "sensing_noise"),
        (("error_weight=-1",), "error_weight"),
        (("event_dropout=0.3", "event_dropout=0.3"), "must differ"),
        (("",), "at least one"),
        (("event_dropout=0.3", "error_weight=-1"), "condition 'error_weight=-1': error_weight"),
        (("shield_margin=0.14", "shield_margin=0"), "one shield_margin"),
    ],
)
def test_bad_conditions_are_refused_at_construction_naming_them(conditions, match):
    from experiments.training import TrainArgs

    with pytest.raises(ValueError, match=match):
        TrainArgs(conditions=conditions)


def test_conditions_train_on_sb3_only():
    from experiments.training import TrainArgs

    with pytest.raises(ValueError, match="backend=.sb3. only"):
        TrainArgs(conditions=("event_dropout=0.3",), backend="benchmarl")


def test_a_run_across_conditions_trains_each_part_under_its_condition(sb3, tmp_path, monkeypatch):
    """Every training part's environment is built under its condition (seen on the built envs, not only on the
    recorded kwargs), and config.json lists each part's."""
    import formation_env.sb3 as sb3_envs
    from experiments.training import train

    built = []

    class Recording(sb3_envs.SB3FormationVecEnv):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            built.append(self)

    monkeypatch.setattr(sb3_envs, "SB3FormationVecEnv", Recording)
    conditions = ("event_dropout=0.3", "event_dropout=0.7 divergence_penalty=20")
    features = (*INVARIANT_FEATURES, "last_trigger_ok")
    run = train(_tiny_args(tmp_path / "both", conditions=conditions, features=features))
    seen = [(e.venv.config.event_dropout, e.venv.config.divergence_penalty) for e in built]
    assert seen == [(0.3, 5.0), (0.7, 20.0)]
    config = json.loads((run / "config.json").read_text())
    assert [(k["event_dropout"], k["divergence_penalty"]) for k in config["env_kwargs"]] == seen
    assert config["training_seeds"]["last"] - config["training_seeds"]["first"] + 1 == 2 * 4  # (copies per part)


def test_delay_features_are_checked_against_every_condition():
    from experiments.training import TrainArgs

    features = (*INVARIANT_FEATURES, "in_flight_fraction")
    TrainArgs(features=features, conditions=("actuation_delay=5", "actuation_delay=10"))  # (every part has one)
    with pytest.raises(ValueError, match="condition 'actuation_delay=0' has none"):
        TrainArgs(features=features, env_options=("actuation_delay=5",), conditions=("actuation_delay=0",))


def test_init_from_a_seed_folder_the_run_writes_is_refused(tmp_path):
    """--seeds 0 1 --out R --init-from R/seed_1 (with --overwrite, seed 1's weights would be removed first)."""
    import shutil

    from baselines.learned import SHIPPED_MODEL
    from experiments.training import TrainArgs

    shutil.copytree(SHIPPED_MODEL, tmp_path / "seed_1")
    with pytest.raises(ValueError, match="this run writes"):
        TrainArgs(init_from=str(tmp_path / "seed_1"), out=str(tmp_path), seeds=(0, 1))
    TrainArgs(init_from=str(tmp_path / "seed_1"), out=str(tmp_path / "tuned"), seeds=(0, 1))
