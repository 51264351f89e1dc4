"""
One configuration path from a run description to a model.

The CLI (``sb3-road train``), the YAML files (``zoo_configs/*.yml``, also in rl-zoo3's format) and the Python API
all go through :func:`build_model`. A configuration is a flat dictionary: the run keys of :data:`RUN_DEFAULTS`
(environment, dataset, mixing strategy, number of steps, evaluation, ...) plus any constructor argument of the
chosen algorithm (``learning_rate``, ``cql_min_q_weight``, ``policy_kwargs``, ...).
"""

import ast
import copy
import difflib
import functools
import importlib
import inspect
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml

#: The algorithms a configuration may name: name -> (module, class).
ALGORITHMS: dict[str, tuple[str, str]] = {
    "calql": ("sb3_road", "CalQL"),
    "cql": ("sb3_road", "CQL"),
    "sac": ("stable_baselines3", "SAC"),
    "td3": ("stable_baselines3", "TD3"),
    "tqc": ("sb3_contrib", "TQC"),
}

#: Algorithms that pre-train offline inside ``learn()`` (their constructor takes ``offline_steps``).
OFFLINE_ALGORITHMS = ("calql", "cql")
# a top-level key of an rl-zoo3 file: a Gymnasium id (``Name-vN``, maybe with a module and a namespace,
# ``module:ns/Name-vN``), ``default`` or ``atari``
ENTRY_KEY = re.compile(r"^(?:[\w.]+:)?(?:[\w.-]+/)?[\w.-]+-v\d+$|^(?:default|atari)$")
#: Run keys that hold names (plots, sweeps): ``-p key=value`` keeps their text as written.
NAME_KEYS = ("label", "task")

#: Run keys (everything that is not a constructor argument of the algorithm) and their defaults.
RUN_DEFAULTS: dict[str, Any] = {
    "env": None,  # environment id (``sb3_road.envs`` is imported first, so its ids are known)
    "algo": "calql",
    "dataset": None,  # Minari id, Minari folder, ``.npz`` path or OfflineDataset
    "download": False,  # download a Minari id missing from the local store (Minari's own download), else never
    "mixing": "road",  # mixing spec, see ``sb3_road.mixing.parse_mixing_spec``
    "mixing_kwargs": {},  # extra arguments of the MixingCallback (update_every_episodes, reward, ...)
    "offline_fraction": 0.5,  # initial offline fraction m of the buffer (before the strategy's first choice)
    "offline_steps": 0,  # gradient steps of offline pre-training
    "online_steps": 10_000,  # environment steps of online fine-tuning
    "seed": 0,
    "device": "auto",
    "eval_every": 5_000,  # environment steps between two evaluations (0: only at the end of each phase)
    "eval_episodes": 10,
    "eval_envs": "auto",  # environment copies that run an evaluation's episodes side by side (auto: up to 20)
    "checkpoint_every": "auto",  # steps between two checkpoints (0: only the final one; auto: see AUTO_CHECKPOINT)
    "deterministic": False,  # deterministic torch algorithms and one thread (same seed: same run, resumed or not)
    "max_q": None,  # stop when |a logged Q-value statistic| exceeds this (None: no bound)
    "env_kwargs": {},
    "policy": "MlpPolicy",
    "label": None,  # the method's name in plots (default: the mixing spec)
    "pretrained": None,  # a pre-training run folder (or its model.zip) to fine-tune from, see training.load_pretrained
    "defaults_from": None,  # the per-domain file whose entry filled in the settings (no config file given)
    "task": None,  # the task's name in plots and sweeps (default: the env id); tells apart datasets of one env
}

#: ``checkpoint_every: auto``: (every, minimum offline + online steps of a run that gets checkpoints at all).
AUTO_CHECKPOINT = (20_000, 100_000)

#: Keys of rl-zoo3's format that are translated into run keys (rl-zoo3 name -> ours).
ZOO_ALIASES = {"n_timesteps": "online_steps"}
#: Keys of rl-zoo3's format that rl-zoo3 consumes itself and that a plain run ignores.
ZOO_IGNORED = ("n_envs", "normalize", "frame_stack", "env_wrapper", "vec_env_wrapper", "monitor_kwargs")
#: The callback that carries the mixing spec in rl-zoo3 files.
ZOO_MIXING_CALLBACK = "sb3_road.zoo.MixingSpecCallback"

#: The buffer mode of the ``balanced-replay`` spec: a BalancedReplayBuffer and its BalancedReplayCallback.
BALANCED_REPLAY_MODE = "balanced-replay"

#: Arguments the run sets itself and that a configuration may not give.
RESERVED = ("env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")


@dataclass
class BuildInfo:
    """
    What :func:`build_model` made besides the model.

    :param config: the fully resolved configuration (JSON/YAML-safe values only)
    :param algorithm_kwargs: the keyword arguments given to the algorithm's constructor
    :param dataset: the offline dataset (``OfflineDataset``) or None
    :param strategy: the mixing strategy object, or None (``buffer`` mode, ``balanced-replay``, or no MixedReplayBuffer)
    :param make_env: a function that makes a fresh environment for evaluation
    """

    config: dict[str, Any]
    algorithm_kwargs: dict[str, Any]
    dataset: Any = None
    strategy: Any = None
    make_env: Any = None
    extras: dict[str, Any] = field(default_factory=dict)


def algorithm_class(name: str) -> type:
    """
    :param name: one of :data:`ALGORITHMS`
    :return: the algorithm class
    """
    key = str(name).lower()
    if key not in ALGORITHMS:
        raise ValueError(f"Unknown algorithm {name!r}{_suggest(key, ALGORITHMS)}; known: {', '.join(ALGORITHMS)}.")
    module, cls = ALGORITHMS[key]
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ValueError(
            f"Algorithm {name!r} needs the package {module!r}: pip install 'sb3_road[extra]' ({error})."
        ) from error


@functools.cache
def algorithm_arguments(cls: type) -> set[str]:
    """
    :param cls: an SB3 algorithm class
    :return: the names of its constructor arguments (up the class hierarchy only through ``**kwargs``)
    """
    names: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        forwards_kwargs = False
        for parameter in inspect.signature(init).parameters.values():
            if parameter.kind == parameter.VAR_KEYWORD:
                forwards_kwargs = True
            elif parameter.kind != parameter.VAR_POSITIONAL and parameter.name != "self":
                names.add(parameter.name)
        # a constructor without **kwargs decides alone what its subclass accepts (CQL hides SAC's n_steps)
        if not forwards_kwargs or klass.__name__ == "BaseAlgorithm":
            break
    return names - set(RESERVED)


@functools.cache
def algorithm_defaults(cls: type) -> dict[str, Any]:
    """
    :param cls: an SB3 algorithm class
    :return: the default value of each constructor argument that has one (as :func:`algorithm_arguments` walks them)
    """
    defaults: dict[str, Any] = {}
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        parameters = inspect.signature(init).parameters.values()
        for parameter in parameters:
            if parameter.default is not parameter.empty:
                defaults.setdefault(parameter.name, parameter.default)
        if not any(p.kind == p.VAR_KEYWORD for p in parameters) or klass.__name__ == "BaseAlgorithm":
            break
    return defaults


#: Lower bounds of numeric algorithm arguments (checked before the model is built, so that a bad value fails at once).
MINIMUM_VALUES = {"batch_size": 1, "buffer_size": 1, "cql_n_actions": 1, "learning_starts": 0, "target_update_interval": 1}
#: Arguments that must lie in [0, 1].
UNIT_INTERVAL = ("gamma", "tau", "cql_temp_min")


def check_algorithm_values(cls: type, config: dict[str, Any]) -> None:
    """
    Check the type and range of the algorithm arguments of a configuration against the constructor's defaults:
    an argument whose default is an int must be an integer, one whose default is a float a finite number.

    :param cls: the algorithm class
    :param config: the configuration
    :raises ValueError: naming the key, the value and what it should be
    """
    defaults = algorithm_defaults(cls)
    for key, value in config.items():
        if key not in defaults or key in RUN_DEFAULTS:
            continue
        default = defaults[key]
        example = f"e.g. {key}: {default!r}"
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{key!r} must be true or false, got {value!r}.")
        elif isinstance(default, int):
            if key == "train_freq" and isinstance(value, (list, tuple)):
                continue
            if isinstance(value, float) and value.is_integer():
                value = config[key] = int(value)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{key!r} must be an integer, got {value!r} ({type(value).__name__}); {example}.")
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
                raise ValueError(f"{key!r} must be a finite number, got {value!r}; {example}.")
        else:
            continue
        if key in MINIMUM_VALUES and value < MINIMUM_VALUES[key]:
            raise ValueError(f"{key!r} must be at least {MINIMUM_VALUES[key]}, got {value}; {example}.")
        if key in UNIT_INTERVAL and not 0 <= value <= 1:
            raise ValueError(f"{key!r} must be in [0, 1], got {value}; {example}.")
        if key.endswith("learning_rate") and value <= 0:
            raise ValueError(f"{key!r} must be positive, got {value}; {example}.")
        if key == "gradient_steps" and (value == 0 or value < -1):
            raise ValueError(f"'gradient_steps' must be at least 1, or -1 (as many as env steps), got {value}.")


def _check_device(device: str) -> None:
    import torch as th

    if str(device).startswith("cuda") and not th.cuda.is_available():
        raise ValueError(
            f"device {device!r}: CUDA is not available on this machine (torch {th.__version__}, "
            f"built with CUDA {th.version.cuda or 'none'}); use --device cpu (or auto)."
        )


def _suggest(key: str, known) -> str:
    matches = difflib.get_close_matches(str(key), [str(k) for k in known], n=1, cutoff=0.5)
    return f" (did you mean {matches[0]!r}?)" if matches else ""


# ---------------------------------------------------------------------------------------------- reading configs
def parse_value(text: str) -> Any:
    """
    Parse a command-line value (``-p key=value``) with YAML rules, also reading ``1e-4`` as a float.

    :param text: the value as typed
    :return: the Python value
    """
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ValueError(f"Cannot parse the value {text!r}: {error}") from error
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """
    :param items: ``key=value`` strings
    :return: the dictionary they describe
    """
    overrides: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"-p expects key=value, got {item!r} (e.g. -p learning_rate=3e-4).")
        key, value = item.split("=", 1)
        if not key.strip():
            raise ValueError(f"-p {item!r} names no key: give key=value (e.g. -p learning_rate=3e-4).")
        key = key.strip()
        # names are kept as written (YAML would read label=0.10 as 0.1, task=007 as 7)
        overrides[key] = value.strip() if key in NAME_KEYS else parse_value(value.strip())
    return overrides


def _restricted_eval(text: str, key: str) -> Any:
    """Evaluate rl-zoo3's string values such as ``"dict(net_arch=[256, 256])"`` without builtins."""
    import torch as th

    names = {"dict": dict, "list": list, "tuple": tuple, "float": float, "int": int, "nn": th.nn, "th": th}
    names["MixedReplayBuffer"] = "MixedReplayBuffer"
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as error:
        raise ValueError(f"Cannot parse {key}={text!r}: {error.msg}") from error
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_"):
            raise ValueError(f"{key}={text!r}: private attributes are not allowed")
    try:
        return eval(compile(tree, "<config>", "eval"), {"__builtins__": {}}, names)
    except Exception as error:
        raise ValueError(f"Cannot evaluate {key}={text!r}: {error}") from error


def read_yaml_file(path: str | os.PathLike, kind: str) -> Any:
    """
    :param path: a YAML file
    :param kind: what the file is, for the errors (``"Config file"``, ``"Grid file"``)
    :return: its content
    :raises ValueError: when the file does not exist or does not parse, naming the line and column
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{kind} {path!r} does not exist.")
    try:
        with open(path) as file:
            return yaml.safe_load(file)
    except yaml.YAMLError as error:
        first_line = str(error).splitlines()[0] if str(error) else type(error).__name__
        mark = getattr(error, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ValueError(f"{kind} {path!r} does not parse as YAML{where}: {first_line}") from error


def load_config_file(path: str | os.PathLike, env_id: str | None = None) -> dict[str, Any]:
    """
    Read a YAML run configuration. Two layouts are accepted:

    - a flat run configuration (``env: ...``, ``algo: ...``, hyper-parameters), as ``sb3-road train`` writes
      into ``config.yml``;
    - rl-zoo3's layout, where the top-level keys are environment ids; ``env_id`` picks the entry
      (or the only one, or ``default``).

    :param path: the YAML file
    :param env_id: the environment to pick from an rl-zoo3 file
    :return: a flat configuration (not yet resolved)
    """
    path = os.fspath(path)
    content = read_yaml_file(path, "Config file")
    if content is None:
        content = {}
    if not isinstance(content, dict):
        raise ValueError(f"Config file {path!r} must hold a mapping of keys to values, not a {type(content).__name__}.")
    if _is_zoo_layout(content):
        entries = {k: v for k, v in content.items()}
        if env_id is not None and env_id in entries:
            config = dict(entries[env_id])
            config["env"] = env_id
        elif env_id is not None and "default" in entries:
            config = dict(entries["default"])
            config["env"] = env_id
        elif env_id is None and len(entries) == 1:
            env_id, config = next(iter(entries.items()))
            config = dict(config)
            config["env"] = env_id
        elif env_id is None:
            raise ValueError(
                f"Config file {path!r} holds several environments ({', '.join(map(str, entries))}); pick one with --env."
            )
        else:
            raise ValueError(
                f"Config file {path!r} has no entry for {env_id!r}{_suggest(env_id, entries)}; "
                f"it has: {', '.join(map(str, entries))}."
            )
        return config
    _check_one_layout(content, f"Config file {path!r}")
    return dict(content)


def _check_one_layout(content: dict[str, Any], source: str) -> None:
    """
    :param content: a flat configuration (not rl-zoo3's layout)
    :param source: what holds it, for the message
    :raises ValueError: when it also holds rl-zoo3 entries (an environment id or ``default`` holding a mapping)
    """
    entries = [str(k) for k, v in content.items() if isinstance(v, dict) and ENTRY_KEY.match(str(k))]
    if entries:
        flat = [str(k) for k in content if str(k) not in entries]
        raise ValueError(
            f"{source} mixes rl-zoo3's layout (entries per environment: {', '.join(entries)}) with top-level run keys "
            f"({', '.join(flat)}); move those keys into each environment's entry, or drop the entries for a flat "
            "configuration."
        )


def _is_zoo_layout(content: dict[str, Any]) -> bool:
    """rl-zoo3's layout: every value is a mapping and no key is a known run key."""
    dict_keys = {"policy_kwargs", "replay_buffer_kwargs", "env_kwargs", "mixing_kwargs"}
    return (
        bool(content)
        and all(isinstance(v, dict) for v in content.values())
        and not (set(content) & (set(RUN_DEFAULTS) | dict_keys))
    )


def normalize_config(config: dict[str, Any]) -> dict[str, Any]:
    """
    Translate rl-zoo3 keys into run keys, evaluate rl-zoo3's string values, fill in the defaults and check every key.

    :param config: a flat configuration
    :return: the resolved configuration (a new dict)
    """
    config = copy.deepcopy(dict(config))
    for zoo_key, key in ZOO_ALIASES.items():
        if zoo_key in config:
            if key in config and config[key] != config[zoo_key]:
                raise ValueError(f"Both {zoo_key!r} and {key!r} are given ({config[zoo_key]} and {config[key]}); keep one.")
            config[key] = config.pop(zoo_key)
    for key in ZOO_IGNORED:
        config.pop(key, None)
    if "callback" in config:
        _read_zoo_callbacks(config)
    for key in ("policy_kwargs", "replay_buffer_kwargs", "env_kwargs", "mixing_kwargs"):
        if isinstance(config.get(key), str):
            config[key] = _restricted_eval(config[key], key)
        if config.get(key) is not None and not isinstance(config[key], dict):
            raise ValueError(f"{key!r} must be a mapping of keys to values, got {config[key]!r}; e.g. {key}: {{}}.")
    buffer_class = config.pop("replay_buffer_class", None)
    if buffer_class is not None and getattr(buffer_class, "__name__", buffer_class) != "MixedReplayBuffer":
        raise ValueError(
            f"replay_buffer_class must be MixedReplayBuffer (the offline data lives there), not {buffer_class!r}."
        )
    buffer_kwargs = dict(config.pop("replay_buffer_kwargs", None) or {})
    for buffer_key, key in (("dataset", "dataset"), ("offline_fraction", "offline_fraction")):
        if buffer_key in buffer_kwargs:
            value = buffer_kwargs.pop(buffer_key)
            if key in config and config[key] != value:
                raise ValueError(f"{key!r} is given twice, as {config[key]!r} and in replay_buffer_kwargs as {value!r}.")
            config[key] = value
    if buffer_kwargs.get("mode") == "buffer":
        buffer_kwargs.pop("mode")
        config.setdefault("mixing", "buffer")
    if buffer_kwargs:
        config["replay_buffer_kwargs"] = buffer_kwargs

    for key, default in RUN_DEFAULTS.items():
        config.setdefault(key, copy.deepcopy(default))
    if config.get("env") is not None and not isinstance(config["env"], str):
        raise ValueError(f"'env' must be a Gymnasium id (a string), got {config['env']!r}; e.g. env: Pendulum-v1.")
    config["algo"] = str(config["algo"]).lower()
    cls = algorithm_class(config["algo"])
    allowed = set(RUN_DEFAULTS) | algorithm_arguments(cls) | {"replay_buffer_kwargs"}
    for key in config:
        if key in RESERVED and key not in RUN_DEFAULTS:
            raise ValueError(f"The key {key!r} is set by the run itself; remove it from the configuration.")
        if key not in allowed:
            entry = (
                f" It holds a mapping: if {key!r} is an rl-zoo3 entry (one environment's settings), move the top-level run"
                " keys into it, or drop it for a flat configuration."
                if isinstance(config[key], dict)
                else ""
            )
            raise ValueError(
                f"Unknown configuration key {key!r}{_suggest(key, allowed)} for algorithm {config['algo']!r}.{entry}"
            )
    if config["checkpoint_every"] == "auto":
        every, minimum = AUTO_CHECKPOINT
        steps = [config[key] for key in ("offline_steps", "online_steps")]
        long_run = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in steps) and sum(steps) >= minimum
        config["checkpoint_every"] = every if long_run else 0
    for key in ("offline_steps", "online_steps", "eval_every", "eval_episodes", "checkpoint_every", "seed"):
        value = config[key]
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
            kind = "a positive" if key == "eval_episodes" else "a non-negative"
            raise ValueError(f"{key!r} must be {kind} integer, got {config[key]!r}.")
        config[key] = int(value)
    if config["eval_episodes"] < 1:
        raise ValueError(f"'eval_episodes' must be at least 1, got {config['eval_episodes']}.")
    eval_envs = config["eval_envs"]
    if eval_envs != "auto":
        if isinstance(eval_envs, float) and eval_envs.is_integer():
            eval_envs = int(eval_envs)
        if (
            not isinstance(eval_envs, (int, np.integer))
            or isinstance(eval_envs, bool)
            or not 1 <= eval_envs <= config["eval_episodes"]
        ):
            raise ValueError(
                f"'eval_envs' must be auto or a whole number from 1 to eval_episodes ({config['eval_episodes']}), "
                f"got {config['eval_envs']!r}."
            )
        config["eval_envs"] = int(eval_envs)
    if config["algo"] not in OFFLINE_ALGORITHMS and config["offline_steps"] > 0:
        raise ValueError(
            f"offline_steps={config['offline_steps']} needs an offline algorithm ({', '.join(OFFLINE_ALGORITHMS)}); "
            f"{config['algo']!r} only fine-tunes online with mixed replay: set offline_steps=0."
        )
    if not isinstance(config["download"], bool):
        raise ValueError(f"'download' must be true or false, got {config['download']!r}.")
    if config["device"] not in ("cpu", "cuda", "auto") and not str(config["device"]).startswith("cuda:"):
        raise ValueError(f"device must be cpu, cuda or auto, not {config['device']!r}.")
    _check_device(config["device"])
    check_algorithm_values(cls, config)
    if not isinstance(config["deterministic"], bool):
        raise ValueError(f"'deterministic' must be true or false, got {config['deterministic']!r}.")
    max_q = config["max_q"]
    if max_q is not None and (isinstance(max_q, bool) or not isinstance(max_q, (int, float)) or not 0 < max_q < math.inf):
        raise ValueError(f"'max_q' must be a positive number (or null for no bound), got {max_q!r}.")
    for key in NAME_KEYS:  # names in plots and sweeps: a number (a YAML file's `label: 1`) is taken as its text
        value = config[key]
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            config[key] = str(value)
        elif value is not None and not (isinstance(value, str) and value.strip()):
            raise ValueError(f"{key!r} must be a name (a non-empty string), got {value!r}; e.g. {key}: my-{key}.")
    if config["env"] is None:
        raise ValueError("No environment given: set 'env' in the config or pass --env ID.")
    return config


def _read_zoo_callbacks(config: dict[str, Any]) -> None:
    """Turn rl-zoo3's ``callback: [sb3_road.zoo.MixingSpecCallback: {spec: ..., ...}]`` into ``mixing``/``mixing_kwargs``."""
    entries = config.pop("callback")
    if entries is None:
        return
    for entry in entries if isinstance(entries, list) else [entries]:
        if not (isinstance(entry, str) or (isinstance(entry, dict) and len(entry) == 1)):
            raise ValueError(
                f"Each rl-zoo3 callback must be a name or a one-key mapping {{name: {{arguments}}}}, got {entry!r}; "
                f"e.g. callback: [{ZOO_MIXING_CALLBACK}: {{spec: road}}]."
            )
        name, kwargs = next(iter(entry.items())) if isinstance(entry, dict) else (entry, {})
        if name != ZOO_MIXING_CALLBACK:
            warnings.warn(f"sb3-road train ignores the rl-zoo3 callback {name!r}; only {ZOO_MIXING_CALLBACK} is read.")
            continue
        if kwargs is not None and not isinstance(kwargs, dict):
            raise ValueError(f"The arguments of {name} must be a mapping, got {kwargs!r}; e.g. {{spec: road}}.")
        kwargs = dict(kwargs or {})
        spec = kwargs.pop("spec", "road")
        for key, value in (("mixing", spec), ("mixing_kwargs", kwargs)):
            if key in config and config[key] != value:
                raise ValueError(f"{key!r} is given twice, as {config[key]!r} and in the callback as {value!r}.")
            config[key] = value


#: The per-domain configuration files of CQL and Cal-QL (rl-zoo3 layout, in ``zoo_configs/``).
DOMAIN_CONFIG_FILES = {"calql": "calql.yml", "cql": "cql.yml"}


def zoo_configs_dir() -> str | None:
    """
    :return: the folder of the project's configuration files: ``zoo_configs/`` beside the package in a source
        checkout, else the copy that ``pip install`` puts in ``<prefix>/share/sb3_road/zoo_configs``; None if neither
    """
    import sys

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for folder in (os.path.join(here, "zoo_configs"), os.path.join(sys.prefix, "share", "sb3_road", "zoo_configs")):
        if os.path.isdir(folder):
            return folder
    return None


def domain_defaults(env_id: str | None, algo: str | None) -> tuple[dict[str, Any], str] | None:
    """
    The per-domain settings of ``zoo_configs/calql.yml`` (or ``cql.yml``) for an environment, which ``sb3-road train``
    uses when no config file is given (as rl-zoo3 takes its hyper-parameters from its own files).

    :param env_id: the environment id
    :param algo: the algorithm name (``calql`` or ``cql``; others have no per-domain file)
    :return: ``(flat config, file path)``, or None when there is no entry for ``env_id``
    """
    name = DOMAIN_CONFIG_FILES.get(str(algo or RUN_DEFAULTS["algo"]).lower())
    folder = zoo_configs_dir()
    if env_id is None or name is None or folder is None or not os.path.isfile(os.path.join(folder, name)):
        return None
    path = os.path.join(folder, name)
    with open(path) as file:
        content = yaml.safe_load(file) or {}
    if env_id not in content:
        return None
    return load_config_file(path, env_id), path


def resolve_config(
    config: "dict[str, Any] | str | os.PathLike | None" = None,
    overrides: dict[str, Any] | None = None,
    env_id: str | None = None,
    use_domain_defaults: bool = False,
) -> dict[str, Any]:
    """
    Merge a config (dict or YAML path) with overrides and normalize it.

    :param config: a dict, a YAML path or None
    :param overrides: keys that replace the config's (CLI options, ``-p``)
    :param env_id: environment id (picks the entry of an rl-zoo3 file, and sets ``env``)
    :param use_domain_defaults: with ``config=None``, start from :func:`domain_defaults` of the environment when it
        has an entry (``sb3-road train --env ID`` without a config file); the result's ``defaults_from`` names the file
    :return: the resolved configuration
    """
    overrides = dict(overrides or {})
    if isinstance(overrides.get("env"), str):  # -p env=ID is --env ID: it also picks the entry of an rl-zoo3 file
        env = overrides.pop("env")
        if env_id is not None and env_id != env:
            raise ValueError(f"--env {env_id} and -p env={env} name two environments; keep one.")
        env_id = env
    if config is None:
        base: dict[str, Any] = {}
        found = None
        if use_domain_defaults:
            found = domain_defaults(env_id, overrides.get("algo"))
        if found is not None:
            base, path = found
            base["defaults_from"] = os.path.relpath(path, os.path.dirname(os.path.dirname(path)))
    elif isinstance(config, dict):
        base = copy.deepcopy(config)
        if _is_zoo_layout(base):
            if env_id is None and len(base) == 1:
                env_id = next(iter(base))
            if env_id not in base:
                raise ValueError(f"No entry for environment {env_id!r}{_suggest(env_id, base)} in the config.")
            base = dict(base[env_id])
        else:
            _check_one_layout(base, "The config")
    else:
        base = load_config_file(config, env_id)
    if env_id is not None:
        base["env"] = env_id
    if "callback" in base:
        _read_zoo_callbacks(base)  # so that --mixing replaces the file's spec instead of clashing with it
    for zoo_key, key in ZOO_ALIASES.items():  # so that --online-steps replaces the file's n_timesteps
        if zoo_key in base and key not in base:
            base[key] = base.pop(zoo_key)
    if base.get("replay_buffer_kwargs") and {"dataset", "offline_fraction"} & set(overrides):
        _lift_buffer_keys(base)  # so that --dataset replaces the file's dataset instead of clashing with it
    base.update(overrides)
    return normalize_config(base)


def _lift_buffer_keys(config: dict[str, Any]) -> None:
    """Move ``dataset`` and ``offline_fraction`` out of rl-zoo3's ``replay_buffer_kwargs`` into run keys."""
    buffer_kwargs = config["replay_buffer_kwargs"]
    if isinstance(buffer_kwargs, str):
        buffer_kwargs = _restricted_eval(buffer_kwargs, "replay_buffer_kwargs")
    buffer_kwargs = dict(buffer_kwargs)
    for key in ("dataset", "offline_fraction"):
        if key in buffer_kwargs:
            value = buffer_kwargs.pop(key)
            if key in config and config[key] != value:
                raise ValueError(f"{key!r} is given twice, as {config[key]!r} and in replay_buffer_kwargs as {value!r}.")
            config[key] = value
    config["replay_buffer_kwargs"] = buffer_kwargs


# ---------------------------------------------------------------------------------------------- building
def make_env_factory(env_id: str, env_kwargs: dict[str, Any] | None = None):
    """
    :param env_id: a Gymnasium id (``sb3_road.envs`` is imported first)
    :param env_kwargs: keyword arguments of ``gym.make``
    :return: a function returning a new environment, with Dict observations flattened
    """
    import gymnasium as gym

    try:
        importlib.import_module("sb3_road.envs")
    except ImportError:
        pass
    if env_id not in gym.envs.registry:
        raise ValueError(f"Unknown environment {env_id!r}{_suggest(env_id, gym.envs.registry)}.")
    kwargs = dict(env_kwargs or {})

    def make_env() -> "gym.Env":
        try:
            env = gym.make(env_id, **kwargs)
        except TypeError as error:  # an argument the environment does not take, or one of the wrong type
            if not kwargs:
                raise
            raise ValueError(
                f"The environment {env_id!r} does not take env_kwargs {kwargs!r}: {' '.join(str(error).split())}. "
                "Give only the arguments of its constructor."
            ) from error
        if isinstance(env.observation_space, gym.spaces.Dict):
            env = gym.wrappers.FlattenObservation(env)
        return env

    return make_env


def load_dataset(source: Any, download: bool = False):
    """
    :param source: Minari id or folder, ``.npz`` path, or OfflineDataset
    :param download: download a Minari id that is not in the local store (``download: true``, ``--download``)
    :return: the OfflineDataset
    """
    from sb3_road import OfflineDataset

    if isinstance(source, OfflineDataset):
        return source
    if source is None:
        raise ValueError("No dataset given: set 'dataset' (a Minari id, a Minari folder or an .npz file) or pass --dataset.")
    try:
        return OfflineDataset.load(source, download=download)
    except ValueError:
        raise
    except Exception as error:
        raise ValueError(f"Cannot read the dataset {source!r}: {type(error).__name__}: {error}") from error


def mixing_from_spec(spec: str, seed: int | None = None) -> tuple[Any, str]:
    """
    Turn a mixing spec into a strategy and a buffer mode.

    :param spec: e.g. ``road``, ``road:c=0.5``, ``fixed:0.3``, ``buffer``
    :param seed: seed of the strategy's random generator
    :return: ``(strategy or None, buffer mode)``; ``buffer`` has no strategy and mode ``"buffer"``; ``balanced-replay``
        gives its :class:`~sb3_road.mixing.BalancedReplaySettings` and mode ``"balanced-replay"``
    """
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"The mixing spec must be a non-empty string such as 'road' or 'fixed:0.3', not {spec!r}.")
    if spec.strip().lower() == "buffer":
        return None, "buffer"
    from sb3_road.mixing import parse_mixing_spec

    try:
        result = _call_with_optional_seed(parse_mixing_spec, spec, seed)
    except (ValueError, TypeError, KeyError) as error:
        raise ValueError(f"Bad mixing spec {spec!r}: {error}") from error
    if isinstance(result, tuple):
        strategy, mode = result
        return strategy, mode or "mixed"
    if result is None:
        return None, "buffer"
    return result, "mixed"


def _call_with_optional_seed(function, spec: str, seed: int | None):
    try:
        parameters = inspect.signature(function).parameters
    except (TypeError, ValueError):  # pragma: no cover
        parameters = {}
    if seed is not None and "seed" in parameters:
        return function(spec, seed=seed)
    return function(spec)


def build_model(
    config: "dict[str, Any] | str | os.PathLike | None" = None,
    overrides: dict[str, Any] | None = None,
    env_id: str | None = None,
    env: Any = None,
    tensorboard_log: str | None = None,
    verbose: int = 0,
) -> tuple[Any, list[Any], BuildInfo]:
    """
    Build the model, its callbacks and the resolved configuration from a configuration.

    :param config: a configuration dict, a YAML path (flat or rl-zoo3 layout) or None
    :param overrides: keys that replace the configuration's
    :param env_id: the environment id (overrides ``env`` of the config)
    :param env: an environment instance to use instead of ``gym.make(env)``
    :param tensorboard_log: TensorBoard folder of the model
    :param verbose: verbosity of the model
    :return: ``(model, callbacks, info)``; ``callbacks`` holds the mixing callback (if any), to pass to ``learn()``
    """
    from sb3_road import MixedReplayBuffer

    resolved = resolve_config(config, overrides, env_id)
    cls = algorithm_class(resolved["algo"])
    make_env = make_env_factory(resolved["env"], resolved["env_kwargs"])
    if env is None:
        env = make_env()
    dataset = load_dataset(resolved["dataset"], download=resolved["download"])
    observation_space = getattr(env, "observation_space", None)
    action_space = getattr(env, "action_space", None)
    try:
        dataset.check_spaces(observation_space, action_space)
    except ValueError as error:
        detail = _dict_keys_mismatch(getattr(dataset, "source_observation_space", None), env) or str(error)
        raise ValueError(
            f"Dataset {resolved['dataset']!r} does not match environment {resolved['env']!r}: {detail}"
        ) from error

    strategy, mode = mixing_from_spec(resolved["mixing"], seed=resolved["seed"])
    buffer_class: type = MixedReplayBuffer
    buffer_kwargs = dict(resolved.get("replay_buffer_kwargs") or {})
    buffer_kwargs.update(dataset=dataset, offline_fraction=float(resolved["offline_fraction"]), mode=mode)
    balanced_replay = None
    if mode == BALANCED_REPLAY_MODE:
        # Balanced Replay: the buffer samples by priority, and its callback trains the density-ratio network
        from sb3_road.common.balanced_replay import BalancedReplayBuffer

        balanced_replay, strategy, buffer_class = strategy, None, BalancedReplayBuffer
        buffer_kwargs.pop("offline_fraction")
        buffer_kwargs.update(init_online_fraction=balanced_replay.init_online_fraction)

    skip = set(RUN_DEFAULTS) | {"replay_buffer_kwargs"}
    kwargs = {key: value for key, value in resolved.items() if key not in skip}
    if resolved["algo"] in OFFLINE_ALGORITHMS:
        kwargs["offline_steps"] = resolved["offline_steps"]
    if "train_freq" in kwargs and isinstance(kwargs["train_freq"], list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    kwargs.update(replay_buffer_class=buffer_class, replay_buffer_kwargs=buffer_kwargs)
    resolved_out = _plain(resolved)  # before the constructor, which fills policy_kwargs in place
    resolved_out["dataset"] = resolved["dataset"] if isinstance(resolved["dataset"], (str, os.PathLike)) else dataset.source
    try:
        model = cls(
            resolved["policy"],
            env,
            seed=resolved["seed"],
            device=resolved["device"],
            verbose=verbose,
            tensorboard_log=tensorboard_log,
            **kwargs,
        )
    except (TypeError, AssertionError) as error:
        raise ValueError(f"Cannot build {cls.__name__} from the configuration: {error}") from error

    callbacks = []
    if strategy is not None:
        callbacks.append(make_mixing_callback(strategy, resolved["mixing_kwargs"]))
    if balanced_replay is not None:
        callbacks.append(make_balanced_replay_callback(balanced_replay, resolved["mixing_kwargs"]))
    info = BuildInfo(
        config=resolved_out,
        algorithm_kwargs=kwargs,
        dataset=dataset,
        strategy=strategy,
        make_env=make_env,
    )
    return model, callbacks, info


def _dict_keys_mismatch(dataset_space: Any, env: Any) -> str | None:
    """Name the keys by which a dataset's Dict observations differ from the environment's (before flattening)."""
    import gymnasium as gym

    wrapper = env
    while wrapper is not None and not isinstance(wrapper, gym.wrappers.FlattenObservation):
        wrapper = getattr(wrapper, "env", None)
    if wrapper is None or not isinstance(dataset_space, gym.spaces.Dict):
        return None
    env_keys, dataset_keys = list(wrapper.env.observation_space.spaces), list(dataset_space.spaces)
    missing = [key for key in env_keys if key not in dataset_keys]
    extra = [key for key in dataset_keys if key not in env_keys]
    if not missing and not extra:
        return None
    parts = [f"lack the key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}"] if missing else []
    parts += [f"have the extra key{'s' if len(extra) > 1 else ''} {', '.join(map(repr, extra))}"] if extra else []
    return (
        f"the dataset's Dict observations {' and '.join(parts)} (the environment's keys: {', '.join(env_keys)}); "
        "use a dataset recorded with this environment's observations."
    )


def make_mixing_callback(strategy: Any, mixing_kwargs: dict[str, Any] | None = None):
    """
    :param strategy: a strategy of ``sb3_road.mixing``
    :param mixing_kwargs: keyword arguments of ``MixingCallback``
    :return: the callback that writes the strategy's choices into the buffer
    """
    from sb3_road.common.callbacks import MixingCallback

    try:
        return MixingCallback(strategy, **dict(mixing_kwargs or {}))
    except TypeError as error:
        raise ValueError(f"Bad mixing_kwargs {mixing_kwargs!r}: {error}") from error


def make_balanced_replay_callback(settings: Any, mixing_kwargs: dict[str, Any] | None = None):
    """
    :param settings: the :class:`~sb3_road.mixing.BalancedReplaySettings` of a ``balanced-replay`` spec
    :param mixing_kwargs: further keyword arguments of ``BalancedReplayCallback`` (``learning_rate``, ``batch_size``,
        ``net_arch``)
    :return: the callback that trains the density-ratio network and writes the priorities
    """
    from sb3_road.common.callbacks import BalancedReplayCallback

    kwargs = dict(mixing_kwargs or {})
    ignored = sorted(key for key in kwargs if key in ("update_every_episodes", "update_every_steps", "reward"))
    if ignored:
        # the config files set them for ROAD's callback; Balanced Replay updates at every gradient step
        warnings.warn(f"balanced-replay has no update interval or reward: mixing_kwargs {', '.join(ignored)} ignored.")
        for key in ignored:
            kwargs.pop(key)
    try:
        return BalancedReplayCallback(temperature=settings.temperature, output=settings.output, **kwargs)
    except TypeError as error:
        raise ValueError(
            f"Bad mixing_kwargs {mixing_kwargs!r} for balanced-replay "
            f"(it takes learning_rate, batch_size, net_arch, output): {error}"
        ) from error


def _plain(value: Any) -> Any:
    """A YAML-safe copy: tuples become lists, numpy scalars Python numbers, classes their names."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)
