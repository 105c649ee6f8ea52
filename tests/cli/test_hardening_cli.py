"""Hardening, second round: the robustness study's arguments, run folders, and size caps (issue 16 items 5, 11,
13, 15, 19). Each test is a hostile input that was mishandled before; docs/hardening.md lists them."""

from __future__ import annotations

import json
import shutil
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

import experiments.robustness as robustness
from baselines.learned import SHIPPED_MODEL, LearnedPolicy
from experiments.robustness import RobustnessArgs
from formation_cli import main
from formation_env.core import INVARIANT_FEATURES

#: A tiny robustness budget: two starts, one policy, a horizon of 20 steps (the noise floor is recorded from step 10).
QUICK, SHORT = ["--episodes", "2", "--policy", "paper", "--quiet"], ["--max-cycles", "20"]
TINY = [*QUICK, *SHORT]


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith(f"formation-env {command}: error: ") and err.count("\n") == 1, err
    return err


@pytest.fixture
def no_runs(monkeypatch):
    """Fail the test if any episode is run (every check must come before the first run)."""

    def refuse(*args, **kwargs):
        raise AssertionError("an episode ran before the arguments were refused")

    monkeypatch.setattr(robustness, "run_batch", refuse)


# ------------------------------------------------------------------ robustness: levels and effects (item 5)
def test_robustness_refuses_an_effect_given_twice_in_levels(tmp_path, capsys, no_runs):
    out = tmp_path / "out" / "r.md"
    assert (
        main(
            [
                "robustness",
                *TINY,
                "--effect",
                "noise",
                "--levels",
                "noise=0,0.01",
                "--levels",
                "noise=0,0.1",
                "--markdown",
                str(out),
            ]
        )
        == 2
    )
    err = _one_line_error(capsys, "robustness")
    assert "--levels" in err and "'noise' twice" in err
    assert not out.parent.exists()


def test_robustness_refuses_levels_of_an_effect_it_does_not_sweep(tmp_path, capsys, no_runs):
    assert main(["robustness", *TINY, "--effect", "noise", "--levels", "delay=0,1", "--json", "-"]) == 2
    err = _one_line_error(capsys, "robustness")
    assert "--levels 'delay=0,1'" in err and "--effect delay" in err
    with pytest.raises(ValueError, match=r"delay_levels .*'delay' is not among effects"):
        RobustnessArgs(effects=("noise",), delay_levels=(0, 1)).validate()
    RobustnessArgs(effects=("noise", "delay"), delay_levels=(0, 1)).validate()  # (swept: accepted)


# ------------------------------------------------------------------ robustness: every combination before any run (19)
@pytest.mark.parametrize(
    "extra, excerpts",
    [
        (["--effect", "noise", "--tol-factor", "1e300", *SHORT], ("--tol-factor = 1e+300",)),
        (["--effect", "noise", "--levels", "noise=0,1e300", *SHORT], ("sensing_noise",)),
        (["--effect", "delay", "--levels", "delay=0,1000000000", *SHORT], ("actuation_delay",)),
        (["--effect", "dropout", "--init-noise", "1e300", *SHORT], ("--init-noise",)),
        (["--effect", "dropout", "--dt", "1e300", *SHORT], ("dt", "MAX_STEP_REWARD")),
        (
            ["--effect", "dropout", "--dt", "1e-9"],
            ("--dt 1e-09", "--max-cycles"),
        ),  # (the default horizon: 1.2e10 steps)
        (["--effect", "noise", "--levels", "noise=0,0.01", "--max-cycles", "1"], ("--max-cycles = 1 leaves no step",)),
    ],
)
def test_robustness_checks_every_setting_before_any_run(extra, excerpts, tmp_path, capsys, no_runs):
    """Each of these was refused only when its run came (after the runs before it)."""
    out = tmp_path / "out" / "r.json"
    assert main(["robustness", *QUICK, *extra, "--json", str(out)]) == 2
    err = _one_line_error(capsys, "robustness")
    assert any(x in err for x in excerpts), err
    assert not out.parent.exists()


def test_robustness_checks_the_tolerances_before_any_policy_runs(monkeypatch, capsys):
    """A tolerance that only the measured floor shows too large (tol_factor x floor above the divergence bound) is
    refused once the floors are measured, before any policy's run."""
    ran = []
    real = robustness.run_batch

    def counting(policy, seeds, **kwargs):
        ran.append(policy.name)
        return real(policy, seeds, **kwargs)

    monkeypatch.setattr(robustness, "run_batch", counting)
    assert (
        main(
            [
                "robustness",
                *TINY,
                "--effect",
                "noise",
                "--levels",
                "noise=0,0.03",
                "--tol-factor",
                "5000",
                "--json",
                "-",
            ]
        )
        == 2
    )
    err = _one_line_error(capsys, "robustness")
    assert "--tol-factor = 5000" in err and "noise 0.03" in err and "divergence_bound" in err
    assert ran == ["always"]  # the floor's run only


# ------------------------------------------------------------------ run folders (items 11, 15, 13)
def _run(tmp_path: Path, name: str = "run") -> Path:
    """A copy of the shipped model's run folder (config.json and policy.npz)."""
    run = tmp_path / name
    run.mkdir()
    for f in ("config.json", "policy.npz"):
        shutil.copy(SHIPPED_MODEL / f, run / f)
    return run


def _edit_config(run: Path, edit) -> Path:
    cfg = json.loads((run / "config.json").read_text())
    edit(cfg)
    (run / "config.json").write_text(json.dumps(cfg))
    return run


def _set(path: str, value):
    """An edit of config.json that sets ``a.b`` to ``value`` (``value`` ``...``: delete it)."""

    def edit(cfg):
        *outer, last = path.split(".")
        d = cfg
        for k in outer:
            d = d[k]
        if value is ...:
            del d[last]
        else:
            d[last] = value

    return edit


@pytest.mark.parametrize(
    "edit, field",
    [
        (_set("training_seeds.first", ...), "training_seeds"),
        (_set("training_seeds", "abc"), "training_seeds"),
        (_set("training_seeds", {"first": 5, "last": 2}), "training_seeds"),
        (_set("training_seeds", {"first": 0.5, "last": 2}), "training_seeds"),
        (_set("features", 5), "features"),
        (_set("features", "descent_cosine"), "features"),
        (_set("features", ["descent_cosine"] * 6), "features"),
        (_set("features", ["descent_cosine", 3]), "features"),
        (_set("features", []), "features"),
        (_set("format", "formation_env.learned_policy/2"), "format"),
        (_set("policy", [128, 128]), "policy"),
        (_set("policy.hidden", ["a", 128]), "policy.hidden"),
        (_set("policy.hidden", [128]), "policy.hidden"),
        (_set("policy.activation", "relu"), "policy.activation"),
        (_set("normalization", {"mean": [0.0] * 6}), "normalization"),
        (_set("env_kwargs", 5), "env_kwargs"),
        (_set("env_kwargs", [{"formation": "double_tetrahedron", "no_such_option": 1}]), "env_kwargs"),
        (_set("observation", "raw"), "observation"),
        (_set("checkpoint", 7), "checkpoint"),
    ],
)
def test_a_malformed_config_field_is_named_with_its_file(edit, field, tmp_path):
    run = _edit_config(_run(tmp_path), edit)
    with pytest.raises(ValueError) as info:
        LearnedPolicy(run)
    text = str(info.value)
    assert str(run / "config.json") in text and field in text and "\n" not in text


def test_a_broken_run_folder_is_one_line_in_evaluate(tmp_path, capsys):
    run = _edit_config(_run(tmp_path), _set("training_seeds", {"last": 15}))
    assert main(["evaluate", "--policy", f"learned:{run}", "--episodes", "1", "--max-cycles", "5", "--quiet"]) == 2
    assert "training_seeds" in _one_line_error(capsys, "evaluate")


@pytest.mark.parametrize("text", ["[" * 100_000 + "]" * 100_000, '{"features": ' + "[" * 100_000 + "]" * 100_000 + "}"])
def test_a_deeply_nested_config_is_refused(text, tmp_path):
    run = _run(tmp_path)
    (run / "config.json").write_text(text)
    with pytest.raises(ValueError, match="config.json"):
        LearnedPolicy(run)
    (run / "checkpoint").mkdir()  # (the checkpoint lookup reads the parent's config.json too)
    with pytest.raises(ValueError, match="config.json"):
        LearnedPolicy(run / "checkpoint")


def test_an_oversized_config_is_refused_unread(tmp_path):
    run = _run(tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    cfg["notes"] = "x" * 2_000_000
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"config.json .*bytes"):
        LearnedPolicy(run)


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _corrupt_member(data: bytes) -> bytes:
    """The zip with a byte of W1's array data flipped (its CRC no longer matches)."""
    out = bytearray(data)
    at = data.index(b"W1.npy") + 200  # (past W1's local header and .npy header, inside its data)
    out[at] ^= 0xFF
    return bytes(out)


@pytest.mark.parametrize("damage", ["empty", "truncated", "npy", "corrupt", "text"])
def test_a_broken_policy_npz_is_refused(damage, tmp_path):
    run = _run(tmp_path)
    path = run / "policy.npz"
    data = path.read_bytes()
    if damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated":
        path.write_bytes(_truncated(data))
    elif damage == "npy":
        np.save(path.with_suffix(".npy"), np.zeros((128, 6)))
        path.with_suffix(".npy").rename(path)
    elif damage == "corrupt":
        path.write_bytes(_corrupt_member(data))
    else:
        path.write_text("not weights")
    with pytest.raises(ValueError) as info:
        LearnedPolicy(run)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def _write_member(
    zf: zipfile.ZipFile, name: str, shape, dtype: str = "<f8", extra_bytes: int = 0, values: np.ndarray | None = None
) -> None:
    """One ``.npy`` member written in 1 MB chunks (zeros unless ``values``), then ``extra_bytes`` of zeros."""
    with zf.open(name, "w", force_zip64=True) as fp:
        np.lib.format.write_array_header_1_0(fp, {"descr": dtype, "fortran_order": False, "shape": tuple(shape)})
        if values is not None:
            fp.write(np.ascontiguousarray(values, dtype=dtype).tobytes())
            left = extra_bytes
        else:
            left = int(np.prod(shape)) * np.dtype(dtype).itemsize + extra_bytes
        chunk = bytes(1 << 20)
        while left:
            n = min(left, len(chunk))
            fp.write(chunk[:n])
            left -= n


def _write_net(path: Path, widths, **member_kwargs) -> None:
    """A deflated policy.npz of zero weights with layer widths ``widths`` (inputs first, 2 outputs last)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for i, (n_in, n_out) in enumerate(zip(widths, widths[1:])):
            _write_member(zf, f"W{i}.npy", (n_out, n_in), **member_kwargs)
            _write_member(zf, f"b{i}.npy", (n_out,))


def _peak_bytes(fn) -> tuple[int, str]:
    """Peak traced bytes while ``fn()`` raises its ValueError, and the message."""
    tracemalloc.start()
    try:
        with pytest.raises(ValueError) as info:
            fn()
        return tracemalloc.get_traced_memory()[1], str(info.value)
    finally:
        tracemalloc.stop()


def test_a_weights_bomb_is_refused_before_decompressing(tmp_path):
    """A network far larger than any trained one, deflated to a small file (zeros), with a config.json that names
    only its features: refused from the members' headers, without decompressing the arrays."""
    run = tmp_path / "bomb"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"features": list(INVARIANT_FEATURES)}))
    _write_net(run / "policy.npz", [6, 2100, 2100, 2])  # 4.4 M parameters, 35 MB as float64
    assert (run / "policy.npz").stat().st_size < 100_000
    peak, text = _peak_bytes(lambda: LearnedPolicy(run))
    assert "parameters" in text and str(run / "policy.npz") in text
    assert peak < 5_000_000


def test_weights_that_disagree_with_the_config_are_refused_before_decompressing(tmp_path):
    run = _run(tmp_path)
    _write_net(run / "policy.npz", [6, 128, 2000, 2])  # config.json says hidden [128, 128]
    peak, text = _peak_bytes(lambda: LearnedPolicy(run))
    assert "W1" in text and "(2000, 128)" in text and "policy.hidden" in text
    assert peak < 5_000_000


def test_a_member_longer_than_its_header_says_is_refused(tmp_path):
    """W0's header says (128, 6) float64 and 30 MB of zeros follow (np.load would stop reading at the header's
    size and accept the file)."""
    run = _run(tmp_path)
    with np.load(SHIPPED_MODEL / "policy.npz") as w:
        layers = {k: w[k] for k in w.files}
    with zipfile.ZipFile(run / "policy.npz", "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, value in layers.items():
            _write_member(zf, f"{name}.npy", value.shape, values=value, extra_bytes=30_000_000 if name == "W0" else 0)
    peak, text = _peak_bytes(lambda: LearnedPolicy(run))
    assert "W0" in text and "bytes" in text
    assert peak < 5_000_000


@pytest.mark.parametrize("dtype", ["<i8", "|O", "<c16"])
def test_weights_that_are_not_real_floats_are_refused(dtype, tmp_path):
    run = _run(tmp_path)
    with zipfile.ZipFile(run / "policy.npz", "w") as zf:
        for i, (n_in, n_out) in enumerate([(6, 128), (128, 128), (128, 2)]):
            for name, shape in ((f"W{i}", (n_out, n_in)), (f"b{i}", (n_out,))):
                _write_member(zf, f"{name}.npy", shape, dtype=dtype if name == "W1" else "<f8")
    with pytest.raises(ValueError, match=r"W1.*float"):
        LearnedPolicy(run)


def test_the_shipped_model_still_loads_and_acts_as_before():
    """The shipped run folder passes every check; its layers are the file's arrays, in float64."""
    policy = LearnedPolicy()
    with np.load(SHIPPED_MODEL / "policy.npz", allow_pickle=False) as w:
        assert len(policy.layers) == len(w.files) // 2
        for i, (W, b) in enumerate(policy.layers):
            assert W.dtype == b.dtype == np.float64
            assert np.array_equal(W, w[f"W{i}"]) and np.array_equal(b, w[f"b{i}"])
    assert [W.shape[0] for W, _ in policy.layers[:-1]] == policy.config["policy"]["hidden"]


# ------------------------------------------------------------------ soak: a cap on copies tied to memory (item 13)
def test_soak_refuses_more_copies_than_memory_holds(capsys):
    from experiments.bench.soak import soak

    assert main(["soak", "--seconds", "1", "--num-envs", "1000000000"]) == 2
    err = _one_line_error(capsys, "soak")
    assert "--num-envs 1000000000" in err and "available" in err and "bytes per copy" in err
    with pytest.raises(ValueError, match="num_envs"):
        soak(1.0, num_envs=10**9)


def test_the_soak_cap_follows_the_available_memory(monkeypatch):
    from experiments.bench import soak as soak_module

    per_copy = soak_module.bytes_per_copy(formation="triangle", init="perturbed", local_frames=True)
    assert per_copy > 0
    monkeypatch.setattr(soak_module, "available_memory", lambda: (100 * per_copy, "test"))
    soak_module.check_num_envs(10, formation="triangle")  # (well within: accepted)
    with pytest.raises(ValueError, match=r"num_envs=1000 .* bytes per copy"):
        soak_module.check_num_envs(1000, formation="triangle")


# ------------------------------------------------------------------ one available_memory for every size check (review)
def _memory_files(tmp_path: Path, available_kb: int, limit: int | None = None, usage: int = 0):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text(f"MemTotal: {2 * available_kb} kB\nMemAvailable: {available_kb} kB\n")
    files = tmp_path / "memory.max", tmp_path / "memory.current"
    files[0].write_text("max" if limit is None else str(limit))
    files[1].write_text(str(usage))
    return str(meminfo), ((str(files[0]), str(files[1])),)


def test_soak_evaluate_and_robustness_read_one_available_memory_with_its_cgroup_limit(tmp_path, monkeypatch):
    """evaluate had its own copy of soak's available_memory, without the cgroup (container) limit and with
    another fallback (4e9 bytes against 2 GiB): a container's evaluation planned for the host's memory."""
    import experiments.evaluation.protocol as be
    from experiments.bench import soak as soak_module
    from formation_env import _memory

    assert be.available_memory is _memory.available_memory is soak_module.available_memory
    meminfo, cgroup = _memory_files(tmp_path, available_kb=8_000_000, limit=2 * 10**9, usage=10**9)
    monkeypatch.setattr(_memory, "MEMINFO", meminfo)
    monkeypatch.setattr(_memory, "CGROUP_FILES", cgroup)
    assert _memory.available_memory() == (10**9, f"the cgroup's limit less its usage ({cgroup[0][0]})")
    episodes = 100_000  # (needs about 2.4 GB: within half of the 8.2 GB MemAvailable, not of the cgroup's 1 GB)
    assert 0.5 * 10**9 < be.memory_estimate(episodes, 5, 2, 1) < 0.5 * 8_000_000 * 1024
    with pytest.raises(ValueError, match=r"episodes 100000 would need .* of the 1 GB available \(the cgroup"):
        be.plan_evaluation(be.EvalArgs(policies=("paper",), episodes=episodes))
    with pytest.raises(ValueError, match=r"episodes 100000 would need .* \(the cgroup"):
        robustness.plan_sweep(RobustnessArgs(policies=("paper",), effects=("delay",), episodes=episodes))
    with pytest.raises(ValueError, match=r"num_envs=10000000 .* \(the cgroup"):
        soak_module.check_num_envs(10**7, formation="triangle")
    monkeypatch.setattr(_memory, "CGROUP_FILES", _memory_files(tmp_path, 8_000_000)[1])  # ("max": no limit)
    be.plan_evaluation(be.EvalArgs(policies=("paper",), episodes=100))


def test_without_meminfo_or_sysconf_every_check_assumes_the_same_2_gib(tmp_path, monkeypatch):
    """Windows has neither /proc/meminfo nor os.sysconf: one fallback for all (evaluate assumed 4e9 bytes)."""
    import experiments.evaluation.protocol as be
    from formation_env import _memory

    monkeypatch.setattr(_memory, "MEMINFO", str(tmp_path / "absent"))
    monkeypatch.delattr(_memory.os, "sysconf", raising=False)
    assert _memory.available_memory()[0] == _memory.FALLBACK_AVAILABLE_BYTES == 2 * 2**30
    with pytest.raises(ValueError, match=r"of the 2.15 GB available \(assumed"):
        be.plan_evaluation(be.EvalArgs(policies=("paper",), episodes=10**6))


def test_the_shared_memory_module_needs_nothing_unix_only():
    """soak.py imports resource (Unix only) at the top; the memory check evaluate and robustness share must not."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['resource'] = None\n"  # (as on Windows: importing it fails)
        "from formation_env._memory import available_memory\n"
        "import experiments.evaluation.protocol, experiments.robustness\n"
        "n, source = available_memory(); assert n > 0 and source, (n, source)\n"
        "assert 'experiments.bench.soak' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


# ------------------------------------------------------------------ robustness: a cap on episodes (review)
@pytest.mark.parametrize("episodes", [10**12, 10**20])
def test_robustness_refuses_a_huge_episode_count_before_listing_its_seeds(episodes, capsys, no_runs):
    """robustness had no episode cap: 10**12 seeds listed in its plan were a MemoryError traceback, 10**20 an
    OverflowError one. Now evaluate's memory check, before any list is built."""
    assert main(["robustness", "--effect", "delay", "--policy", "paper", "--quiet", "--episodes", str(episodes)]) == 2
    err = _one_line_error(capsys, "robustness")
    assert f"--episodes {episodes} would need about" in err and "recorded steps" in err and "fit at once" in err


# ------------------------------------------------------------------ CLI messages name flags, not fields (review)
@pytest.mark.parametrize(
    "argv, excerpt",
    [
        (["robustness", *QUICK, "--effect", "noise", "--tol-factor", "1e300"], "--tol-factor = 1e+300 is too large"),
        (["robustness", *QUICK, "--effect", "noise", "--max-cycles", "1"], "--max-cycles = 1 leaves no step"),
        (["train", "--seeds", "1", "1"], "--seeds must all differ, got [1, 1]"),
        (["train", "--seeds", "1", "2", "--workers", "1000000"], "--workers must be at most this machine's"),
        (["evaluate", "--policy", "paper", "--dt", "1e10"], "--dt must be at most MAX_STEP_UNITS"),
    ],
)
def test_cli_messages_name_the_flag_not_the_dataclass_field(argv, excerpt, capsys, no_runs):
    assert main(argv) == 2
    err = _one_line_error(capsys, argv[0])
    assert excerpt in err, err


def test_flags_replace_fields_only_where_they_stand_alone():
    """The one mechanism (formation_cli.common.name_flags) leaves identifiers, quoted keys and flags alone; the
    Python API keeps the field names."""
    import argparse

    from experiments.training import TrainArgs
    from formation_cli.common import name_flags

    args = argparse.Namespace(_flags={"seed": "--seed", "seeds": "--seeds", "max_cycles": "--max-cycles"})
    text = "seed 3, seeds (1 2), max_cycles = 4; seed_<s>, 'seed', --seed, config.seed, the formation's seeds."
    assert name_flags(text, args, TrainArgs) == (
        "--seed 3, --seeds (1 2), --max-cycles = 4; seed_<s>, 'seed', --seed, config.seed, the formation's --seeds."
    )
    with pytest.raises(ValueError, match=r"^seeds must all differ"):
        TrainArgs(seeds=(1, 1))
    with pytest.raises(ValueError, match=r"^tol_factor = 1e\+300 is too large"):
        robustness.plan_sweep(
            RobustnessArgs(policies=("paper",), effects=("noise",), episodes=2, max_cycles=20, tol_factor=1e300)
        )
