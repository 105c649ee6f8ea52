"""A trained policy as a baseline :class:`~baselines.policies.Policy`, acting in numpy.

``LearnedPolicy(run_folder)`` reads ``config.json`` and ``policy.npz`` (written
by :func:`experiments.training.train`, either backend; for an RLlib run the
checkpoint folder inside it, ``RUN/checkpoint``, names the run too) and acts for each agent from that agent's own
observation row only: the row's invariant features (the very call the
environment's ``observation="invariant"`` makes) through the actor network,
then the argmax of its two logits (deterministic). It needs no torch, and it
acts on raw or invariant observations alike, on any formation.

Both files are checked before use, with messages that name the file and the
field: every field of ``config.json`` that this module or evaluate reads
(:func:`check_run_config`), and ``policy.npz`` member by member from the
``.npy`` headers (shapes through ``policy.hidden``, at most
:data:`MAX_PARAMETERS` weights, sizes as the headers say) before any array is
decompressed. No pickle is ever loaded.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from formation_env.core import INVARIANT_FEATURES
from formation_env.core.features import DELAY_FEATURES, FEATURE_NAMES, check_features

from .policies import MarginTrigger, Policy

__all__ = [
    "LearnedPolicy",
    "SHIPPED_MODEL",
    "SHIPPED_NOISE_MODEL",
    "read_config",
    "check_run_config",
    "write_run",
    "RUN_FORMAT",
    "RUN_FILES",
    "RUN_GLOBS",
    "RUN_DIRS",
    "MAX_PARAMETERS",
]

#: The model shipped with the project (``formation-env evaluate --policy learned``).
SHIPPED_MODEL = Path(__file__).parent / "models" / "ppo_trigger"
#: The model shipped for sensing noise (``--policy learned-noise``): trained at noise 1e-3 of the mean distance,
#: with events after convergence costing (docs/learning/noise.md).
SHIPPED_NOISE_MODEL = Path(__file__).parent / "models" / "ppo_trigger_noise"


#: The run-folder layout this module reads and writes (:func:`write_run`): config.json's ``format``.
RUN_FORMAT = "formation_env.learned_policy/1"
#: What a run folder's layout owns (either backend): ``--overwrite`` removes these and nothing else.
RUN_FILES = ("model.zip", "policy.npz", "config.json", "progress.csv")
#: ... and these patterns (SB3's TensorBoard files) and folders (RLlib's checkpoint).
RUN_GLOBS = ("events.out.tfevents.*",)
RUN_DIRS = ("checkpoint",)

#: The only activation and action the numpy actor implements (config.json's ``policy``).
ACTIVATION, ACTION = "tanh", "argmax of the logits"
#: Largest config.json read (the shipped one is 2 KB; a run's config holds arguments and versions, never data).
MAX_CONFIG_BYTES = 1 << 20
#: Largest actor network loaded, in weights and biases: 228 times the shipped 128x128 network (17,538), room
#: for a 2000x2000 hidden pair. Loading and acting cost grow with it: evaluate's default run of the learned
#: policy (100 episodes x 1,200 steps x 5 agents) costs that many multiply-adds per agent-step.
MAX_PARAMETERS = 4_000_000
#: Largest number of layers (hidden + output): far beyond any MLP train builds (net_arch; two hidden by default),
#: and it bounds the numbers of members read from policy.npz and of products per step.
MAX_LAYERS = 64
#: Largest policy.npz on disk: every parameter as float64 (np.savez stores members uncompressed) plus its zip and
#: .npy headers (under 1 KB per member; 1 MB in all covers MAX_LAYERS layers).
MAX_WEIGHTS_BYTES = 8 * MAX_PARAMETERS + (1 << 20)
#: .npy format versions read (np.savez writes 1.0, or 2.0 for headers over 64 KB; 3.0 only adds utf-8 field names
#: of structured dtypes, which weights never have).
NPY_VERSIONS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
#: What reading a damaged zip or .npy member can raise (beside ValueError): truncated data, a bad CRC or
#: deflate stream, an encrypted or unsupported member.
_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, RuntimeError, NotImplementedError)


def write_run(
    out, weights: dict[str, np.ndarray], env_kwargs: list[dict], features, timesteps: int, libraries: dict, **extra
) -> dict:
    """``policy.npz`` and ``config.json`` of a run folder, for either backend (the model itself is the caller's)."""
    import formation_env

    if weights["W0"].shape[1] != len(features):
        raise ValueError(f"the model reads {weights['W0'].shape[1]} inputs, but features lists {len(features)}")
    hidden = [weights[f"W{k}"].shape[0] for k in range(len(weights) // 2 - 1)]
    out = Path(out)
    # (numpy's stubs take a ** of arrays for its allow_pickle keyword too)
    np.savez(out / "policy.npz", **weights)  # type: ignore[arg-type]
    config = {
        "format": RUN_FORMAT,
        "env_kwargs": env_kwargs,
        "observation": "invariant",
        "features": list(features),
        "policy": {"hidden": list(hidden), "activation": ACTIVATION, "action": ACTION},
        "normalization": None,
        "timesteps": int(timesteps),
        **extra,
        "versions": _versions(formation_env.__version__, libraries),
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return config


def _versions(own: str, libraries: dict) -> dict:
    import platform

    return {"formation_env": own, **libraries, "numpy": np.__version__, "python": platform.python_version()}


def _show(value, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a message stays one short line)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def read_config(path: Path) -> dict:
    """``path`` (a run folder's config.json) as a dict: a ``ValueError`` naming the file if it is too large,
    unreadable, not JSON (or nested too deeply to parse) or not a JSON object."""
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ValueError(
                f"{path} holds {size} bytes, more than a run's config.json may (MAX_CONFIG_BYTES = {MAX_CONFIG_BYTES})"
            )
        text = path.read_bytes().decode("utf-8")
        config = json.loads(text)
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except RecursionError:
        raise ValueError(f"{path} is nested too deeply to be a run's config.json") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(config, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(config).__name__}")
    return config


def check_run_config(config: dict, path) -> list[int] | None:
    """Check every field of a run's config.json that LearnedPolicy or evaluate reads (``path`` names the file in
    the messages); return the ``policy.hidden`` sizes (None when the config does not list them).

    ``features`` (required): distinct names of FEATURE_NAMES (the six INVARIANT_FEATURES and the optional
    ones of :mod:`formation_env.core.features`). When present: ``format`` is RUN_FORMAT;
    ``observation`` is "invariant"; ``policy`` an object whose ``hidden`` lists positive layer sizes,
    ``activation`` is "tanh" and ``action`` the argmax of the logits; ``normalization`` is null (the actor reads
    the features as they are); ``env_kwargs`` a non-empty list of objects of EnvConfig's arguments (JSON scalars);
    ``training_seeds`` ``{"first": int, "last": int}`` with 0 <= first <= last; ``checkpoint`` a folder inside the
    run (relative, no ``..``).
    """
    from dataclasses import fields

    from formation_env.config import EnvConfig

    def bad(field: str, expected: str, value) -> ValueError:
        return ValueError(f"{path}: field {field!r} must be {expected}, got {_show(value)}")

    names = config.get("features")
    try:
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ValueError
        check_features(names)  # (distinct, known, at least one)
    except ValueError:
        raise bad("features", f"a list of distinct names from {list(FEATURE_NAMES)}", names) from None
    if "format" in config and config["format"] != RUN_FORMAT:
        raise bad("format", f"{RUN_FORMAT!r} (the run layout this version reads)", config["format"])
    if "observation" in config and config["observation"] != "invariant":
        raise bad("observation", "'invariant' (the actor reads invariant features)", config["observation"])
    hidden = None
    if "policy" in config:
        policy = config["policy"]
        if not isinstance(policy, dict):
            raise bad("policy", 'an object {"hidden": [sizes], "activation": "tanh", ...}', policy)
        if "hidden" in policy:
            hidden = policy["hidden"]
            if (
                not isinstance(hidden, list)
                or len(hidden) >= MAX_LAYERS
                or not all(_is_int(h) and 0 < h <= MAX_PARAMETERS for h in hidden)
            ):
                raise bad("policy.hidden", f"a list of fewer than {MAX_LAYERS} positive layer sizes", hidden)
        for key, want in (("activation", ACTIVATION), ("action", ACTION)):
            if key in policy and policy[key] != want:
                raise bad(f"policy.{key}", f"{want!r} (the only one the numpy actor implements)", policy[key])
    if config.get("normalization", None) is not None:
        raise bad("normalization", "null (the actor reads the features unnormalised)", config["normalization"])
    if "env_kwargs" in config:
        kwargs, known = config["env_kwargs"], {f.name for f in fields(EnvConfig)}
        if not isinstance(kwargs, list) or not kwargs or not all(isinstance(k, dict) for k in kwargs):
            raise bad("env_kwargs", "a non-empty list of objects (one per training formation)", kwargs)
        for i, k in enumerate(kwargs):
            unknown = sorted(set(k) - known)
            if unknown:
                raise bad(f"env_kwargs[{i}]", "environment arguments (EnvConfig's fields)", unknown)
            odd = [name for name, v in k.items() if v is not None and not isinstance(v, (str, int, float, bool))]
            if odd:
                raise bad(f"env_kwargs[{i}].{odd[0]}", "a string, number, boolean or null", k[odd[0]])
    if "training_seeds" in config:
        seeds = config["training_seeds"]
        if not (
            isinstance(seeds, dict)
            and _is_int(seeds.get("first"))
            and _is_int(seeds.get("last"))
            and 0 <= seeds["first"] <= seeds["last"]
        ):
            raise bad("training_seeds", 'an object {"first": int, "last": int} with 0 <= first <= last', seeds)
    if "checkpoint" in config:
        _check_checkpoint(config["checkpoint"], path)
    return hidden


def _check_checkpoint(value, path) -> str:
    """config.json's ``checkpoint``: the name of a folder inside the run (relative, no ``..``)."""
    if not isinstance(value, str) or not value or os.path.isabs(value) or ".." in Path(value).parts:
        raise ValueError(
            f"{path}: field 'checkpoint' must be the name of a folder inside the run (relative, no "
            f"'..'), got {_show(value)}"
        )
    return value


def _npy_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path) -> tuple[tuple, np.dtype, int]:
    """``(shape, dtype, data bytes)`` of one ``.npy`` member, from its header alone (nothing else decompressed)."""
    name = info.filename
    if info.flag_bits & 0x1:
        raise ValueError(f"{path}: member {name} is encrypted")
    with zf.open(info) as fp:
        version = np.lib.format.read_magic(fp)
        if version not in NPY_VERSIONS:
            raise ValueError(f"{path}: member {name} has .npy format {version}; expected one of {sorted(NPY_VERSIONS)}")
        shape, _, dtype = NPY_VERSIONS[version](fp)
        header_bytes = fp.tell()
    if dtype.kind != "f" or dtype.itemsize > 8:
        raise ValueError(f"{path}: member {name} holds {dtype}; expected a float array (float16/32/64)")
    data_bytes = math.prod(shape) * dtype.itemsize
    if info.file_size != header_bytes + data_bytes:
        raise ValueError(
            f"{path}: member {name} holds {info.file_size} bytes, but its header ({shape}, {dtype}) "
            f"says {header_bytes + data_bytes}"
        )
    return shape, dtype, data_bytes


def _load_layers(
    path: Path, n_inputs: int, hidden: list[int] | None = None, source: str = "policy.hidden"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(W, b), ...]`` from ``policy.npz``, checked before any array is decompressed: the members are
    ``W0, b0, ..., Wk, bk``, each ``.npy`` header's shape chains from ``n_inputs`` through ``hidden`` (if given,
    else whatever widths the headers say) to two logits, within MAX_PARAMETERS, each member's size is what its
    header says; then the arrays are read (no pickle) and must be finite."""
    try:
        size = path.stat().st_size
        if size > MAX_WEIGHTS_BYTES:
            raise ValueError(
                f"{path} holds {size} bytes, more than a network of MAX_PARAMETERS = {MAX_PARAMETERS} "
                f"parameters needs ({MAX_WEIGHTS_BYTES})"
            )
        if not zipfile.is_zipfile(path):
            raise ValueError(f"{path} is not an .npz archive (a zip of .npy arrays, as numpy.savez writes)")
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            names = [i.filename for i in infos]
            k = len(names) // 2
            if (
                len(set(names)) != len(names)
                or not 1 <= k <= MAX_LAYERS
                or set(names) != {f"{p}{i}.npy" for i in range(k) for p in "Wb"}
            ):
                raise ValueError(
                    f"{path} must hold W0, b0, ..., Wk, bk (at most {MAX_LAYERS} layers), got {_show(sorted(names))}"
                )
            if hidden is not None and k != len(hidden) + 1:
                raise ValueError(f"{path} holds {k} layers, but {source} {hidden} says {len(hidden) + 1}")
            by_name = {i.filename: i for i in infos}
            width, parameters = n_inputs, 0
            outs = [*hidden, 2] if hidden is not None else [None] * (k - 1) + [2]  # (two logits: hold, trigger)
            for i, out in enumerate(outs):
                (w_shape, _, _), (b_shape, _, _) = (_npy_header(zf, by_name[f"{p}{i}.npy"], path) for p in "Wb")
                expected = f"({out if out is not None else 'k'}, {width})"
                if len(w_shape) != 2 or w_shape[1] != width or (out is not None and w_shape[0] != out):
                    where = f" ({source} {hidden})" if hidden is not None else ""
                    raise ValueError(f"{path}: W{i} has shape {w_shape}; expected {expected}{where}")
                if b_shape != (w_shape[0],):
                    raise ValueError(f"{path}: b{i} has shape {b_shape}; expected ({w_shape[0]},)")
                parameters += math.prod(w_shape) + w_shape[0]
                if parameters > MAX_PARAMETERS:
                    raise ValueError(
                        f"{path} holds a network of more than {parameters} parameters (layers 0..{i}); "
                        f"at most MAX_PARAMETERS = {MAX_PARAMETERS} are loaded"
                    )
                width = w_shape[0]
            layers: list[tuple[np.ndarray, np.ndarray]] = []
            for i in range(k):  # (every header checked: now the arrays, each its header's size)
                pair = []
                for p in "Wb":
                    with zf.open(by_name[f"{p}{i}.npy"]) as fp:
                        pair.append(np.asarray(np.lib.format.read_array(fp, allow_pickle=False), np.float64))
                layers.append((pair[0], pair[1]))
    except ValueError as exc:
        text = str(exc)
        raise ValueError(
            text if text.startswith(str(path)) else f"cannot read the actor weights {path}: {text}"
        ) from None
    except _READ_ERRORS as exc:
        raise ValueError(f"cannot read the actor weights {path}: {type(exc).__name__}: {exc}") from None
    for i, (W, b) in enumerate(layers):
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise ValueError(f"{path}: layer {i} holds non-finite weights")
    return layers


def _run_folder(path: Path) -> Path:
    """``path``, or the run folder holding it when ``path`` is that run's RLlib checkpoint folder."""
    parent = path.parent
    if path.is_dir() and not (path / "config.json").is_file() and (parent / "config.json").is_file():
        config = read_config(parent / "config.json")
        if "checkpoint" in config:
            checkpoint = _check_checkpoint(config["checkpoint"], parent / "config.json")
            if (parent / checkpoint).resolve() == path.resolve():
                return parent
    return path


class LearnedPolicy(Policy):
    """The deterministic actor of a run folder; see the module docstring."""

    needs_raw = False

    def __init__(self, path: str | os.PathLike = SHIPPED_MODEL, name: str | None = None, shield: float | None = None):
        """``shield``: the margin of the margin-rule shield to act with (docs/margin.md); None (default) takes
        the one the run was trained with (its env's ``shield_margin``, 0 when none), 0 acts without."""
        self.path = _run_folder(Path(path))
        cfg_file, weights_file = self.path / "config.json", self.path / "policy.npz"
        for f in (cfg_file, weights_file):
            if not f.is_file():
                raise ValueError(
                    f"{self.path} is not a run folder: {f.name} is missing (formation-env train writes one)"
                )
        self.config = read_config(cfg_file)
        hidden = check_run_config(self.config, cfg_file)
        names = self.config["features"]
        #: The features the network reads, in its input order (config.json's ``features``).
        self.feature_names: tuple[str, ...] = tuple(names)
        #: Columns of the env's invariant rows the network reads (set by bind, for an invariant env).
        self.columns: list[int] = []
        self.layers = _load_layers(weights_file, len(names), hidden, f"policy.hidden of {cfg_file}")
        self.name = name or "learned"
        trained = [kw.get("shield_margin", 0.0) for kw in self.config.get("env_kwargs") or [] if isinstance(kw, dict)]
        if shield is not None and (
            isinstance(shield, bool)
            or not isinstance(shield, (int, float, np.integer, np.floating))
            or not 0.0 <= shield < 1.0
        ):
            raise ValueError(f"shield must be None (the run's own), 0 (none) or a margin in (0, 1), got {shield!r}")
        self.shield_margin = float(max(trained, default=0.0) if shield is None else shield)
        #: The margin rule the policy fires with as well (None without a shield).
        self.shield: MarginTrigger | None = MarginTrigger(self.shield_margin) if self.shield_margin else None

    def bind(self, env) -> LearnedPolicy:
        if self.shield is not None:
            if env.config.observation != "raw":
                raise ValueError(
                    f"{self.path} acts with a margin shield (shield_margin={self.shield_margin:g}, as trained), which "
                    f"reads raw observations; the env has observation={env.config.observation!r} (pass shield=0 to "
                    "act without it)"
                )
            self.shield.bind(env)
        delayed = [f for f in self.feature_names if f in DELAY_FEATURES]
        if delayed and not env.config.actuation_delay:
            raise ValueError(
                f"{self.path} reads {delayed}, which describe an actuation delay, and the env has none "
                "(actuation_delay=0): act with it under a delay, or with a run that does not read them"
            )
        self._invariant_input = env.config.observation == "invariant"
        if self._invariant_input:
            shown = tuple(getattr(env.config, "features", None) or INVARIANT_FEATURES)
            missing = [f for f in self.feature_names if f not in shown]
            if missing:
                raise ValueError(
                    f"{self.path} reads {missing}, which the env's invariant rows do not hold (its features: "
                    f"{list(shown)}): give the env features={list(self.feature_names)}, or raw observations"
                )
            self.columns = [shown.index(f) for f in self.feature_names]
        super().bind(env)
        self._size = env.obs_size
        return self

    def features(self, observations) -> np.ndarray:
        """``(..., n, k)`` features the network reads, from raw or invariant observations ``(..., n, obs_dim)``."""
        if not hasattr(self, "layout"):
            raise RuntimeError("LearnedPolicy.features() before bind(env)")
        obs = np.asarray(observations)
        if obs.ndim < 2 or obs.shape[-1] != self._size or obs.shape[-2] != self.formation.n:
            raise ValueError(f"observations must have shape (..., {self.formation.n}, {self._size}), got {obs.shape}")
        if self._invariant_input:
            return obs.astype(np.float64)[..., self.columns]
        # The env casts its features to float32: do the same so both paths act identically.
        return self.layout.invariant(obs, features=self.feature_names).astype(np.float32).astype(np.float64)

    def logits(self, features: np.ndarray) -> np.ndarray:
        """``(..., 2)`` logits of hold / trigger from ``(..., k)`` features (tanh hidden layers)."""
        h = np.asarray(features, dtype=np.float64)
        for W, b in self.layers[:-1]:
            h = np.tanh(h @ W.T + b)
        W, b = self.layers[-1]
        return h @ W.T + b

    def act(self, observations, state=None) -> np.ndarray:
        z = self.logits(self.features(observations))
        actions = (z[..., 1] > z[..., 0]).astype(np.int64)
        return actions if self.shield is None else actions | self.shield.act(observations)

    def __repr__(self) -> str:
        return f"LearnedPolicy({str(self.path)!r})"
