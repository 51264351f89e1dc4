"""
Complete training checkpoints: everything a killed run needs to go on as if it had never stopped.

A checkpoint is one folder. It holds:

- ``model.pt``: the policy, every optimizer (actor, critics, entropy coefficient, CQL's Lagrange multiplier
  ``alpha'``), the torch variables (``log_ent_coef``, ``log_alpha_prime``) and the algorithm's counters
  (``num_timesteps``, ``_n_updates``, ``_n_offline_updates``, ``_episode_num``, the last observation, ...);
- ``replay_buffer.npz``: the online part of the replay buffer (the filled rows, with the online returns-to-go of a
  :class:`~sb3_road.common.buffers.MixedReplayBuffer`); a buffer class may name more of its attributes to keep in
  ``checkpoint_attributes`` (they go into ``state.pkl``). The offline data is never copied: it is read again from
  its source, and :func:`dataset_checksum` tells whether it is still the same;
- ``mixing_state.json``: the mixing callback's :meth:`~sb3_road.common.callbacks.MixingCallback.state_dict`
  (the strategy's values, counts, history and random state);
- ``state.pkl``: the random states of Python, numpy and torch, of the action space and of every environment
  wrapped in :class:`ResumableEnv`, the logger's values not yet written, and whatever the caller adds
  (``run_state``: evaluations, schedules, ...);
- the caller's extra files (``files``: e.g. ``progress.csv`` as it stood);
- ``manifest.json``, written last: the step counters, the dataset checksum and the file list.

The folder is written under a temporary name and renamed into place (one atomic ``rename``), so a kill at any
moment leaves the previous complete checkpoint intact; :func:`latest_checkpoint` only returns complete ones.

An environment's state cannot be pickled in general (MuJoCo environments pickle as their constructor arguments).
:class:`ResumableEnv` records instead what made the state: the random generators before the last ``reset`` and
the actions since. :meth:`ResumableEnv.restore` resets with those generators and replays the actions, which
rebuilds the state exactly for any environment whose randomness comes from its ``np_random`` generators.

The public API: :func:`save_checkpoint`, :func:`load_checkpoint`, :func:`latest_checkpoint`,
:func:`dataset_checksum`, :class:`ResumableEnv`, :func:`checkpoint_size_estimate`.
"""

import copy
import hashlib
import json
import os
import pickle
import random
import shutil
import time
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import recursive_getattr, recursive_setattr

__all__ = [
    "CHECKPOINT_PREFIX",
    "CheckpointError",
    "EnvStepError",
    "EnvStepGuard",
    "EvaluationEnvError",
    "ResumableEnv",
    "checkpoint_name",
    "checkpoint_size_estimate",
    "dataset_checksum",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "prune_checkpoints",
    "save_checkpoint",
]

CHECKPOINT_VERSION = 1
CHECKPOINT_PREFIX = "ckpt-"
MANIFEST = "manifest.json"

#: Attributes of an SB3 algorithm that change while it trains and that ``model.pt`` keeps.
MODEL_ATTRIBUTES = (
    "num_timesteps",
    "_total_timesteps",
    "_num_timesteps_at_start",
    "_episode_num",
    "_n_updates",
    "_n_offline_updates",
    "_current_progress_remaining",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "ep_info_buffer",
    "ep_success_buffer",
    "action_noise",
)

#: Fields of the online part of SB3's ReplayBuffer (and of MixedReplayBuffer) that ``replay_buffer.npz`` keeps.
BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts", "mc_returns")


class CheckpointError(ValueError):
    """A checkpoint that cannot be written or used (missing, incomplete, or for another run or dataset)."""


class EnvStepError(RuntimeError):
    """The environment's ``step`` raised; the original exception is its ``__cause__``."""


# ---------------------------------------------------------------------------------------------- environments
def _env_generators(env: gym.Env) -> dict[str, Any]:
    """The random generators of an environment and of the environments it holds (PointMaze holds a MuJoCo env)."""
    found: dict[str, Any] = {}

    def visit(obj: Any, path: str, depth: int) -> None:
        if id(obj) in seen or depth > 3:
            return
        seen.add(id(obj))
        if isinstance(obj, gym.Env):
            found[path] = obj  # its _np_random may still be None (made at the first seeded reset)
        for name, value in vars(obj).items():
            if isinstance(value, gym.Env):
                visit(value, f"{path}.{name}", depth + 1)

    seen: set[int] = set()
    visit(env.unwrapped, "env", 0)
    return found


class EvaluationEnvError(EnvStepError):
    """An evaluation environment's ``step`` raised (an :class:`EnvStepError` of the evaluation, not of training)."""


class EnvStepGuard(gym.Wrapper):
    """
    Turn an exception of the wrapped environment's ``step`` into an :class:`EnvStepError` (the original is its
    ``__cause__``), so that a run can tell a broken environment from its own errors.

    :param env: the environment
    """

    def step(self, action):
        try:
            return self.env.step(action)
        except Exception as error:
            raise EnvStepError(f"the environment's step() raised {type(error).__name__}: {error}") from error


class ResumableEnv(EnvStepGuard):
    """
    Record what an environment's state is made of, so that a checkpoint can rebuild it: the random generators
    before the last ``reset`` (its own and those of the environments it holds), the ``seed`` and ``options`` of
    that reset, and the actions since. It also turns an exception of the wrapped ``step`` into an
    :class:`EnvStepError`, so that a run can tell a broken environment from its own errors.

    Put it outside SB3's ``Monitor`` (``ResumableEnv(Monitor(env))``), so that replaying the actions also rebuilds
    the episode's return that ``Monitor`` reports.

    :param env: the environment
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._reset_seed: int | None = None
        self._reset_options: dict[str, Any] | None = None
        self._generators_before_reset: dict[str, Any] | None = None
        self._actions: list[Any] = []
        self._broken = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._generators_before_reset = {
            path: copy.deepcopy(owner._np_random) for path, owner in _env_generators(self.env).items()
        }
        self._reset_seed, self._reset_options = seed, copy.deepcopy(options)
        self._actions = []
        self._broken = False
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        try:
            result = super().step(action)
        except EnvStepError:
            self._broken = True
            raise
        self._actions.append(np.array(action, copy=True))
        return result

    def get_state(self) -> dict[str, Any] | None:
        """:return: what :meth:`restore` needs, or None when the state is unknown (after a failed step)"""
        if self._broken:
            return None
        if self._generators_before_reset is None:
            return {"fresh": True}  # never reset: a freshly made environment is already in this state
        return {
            "seed": self._reset_seed,
            "options": copy.deepcopy(self._reset_options),
            "generators": copy.deepcopy(self._generators_before_reset),
            "actions": [a.copy() for a in self._actions],
        }

    def restore(self, state: dict[str, Any]) -> Any:
        """
        Rebuild the recorded state: set the generators, reset, and replay the actions.

        :param state: what :meth:`get_state` returned
        :return: the current observation after the replay (None for an environment that was never reset)
        """
        if state.get("fresh"):
            return None
        owners = _env_generators(self.env)
        if set(owners) != set(state["generators"]):
            raise CheckpointError(
                f"The environment holds random generators at {sorted(owners)}, the checkpoint at "
                f"{sorted(state['generators'])}: it was made with another environment."
            )
        for path, generator in state["generators"].items():
            owners[path]._np_random = copy.deepcopy(generator)
        seed = state["seed"]
        obs, _ = self.reset(seed=seed, options=state["options"])
        # reset() recorded the generators as they were just set, which is what the checkpoint held
        for action in state["actions"]:
            obs, *_ = self.step(action)
        return obs


def _dummy_envs(vec_env: Any) -> list[Any] | None:
    """The sub-environments of a DummyVecEnv (through VecEnv wrappers), or None for other vectorised envs."""
    while vec_env is not None and not hasattr(vec_env, "envs") and hasattr(vec_env, "venv"):
        vec_env = vec_env.venv
    return getattr(vec_env, "envs", None)


def _env_states(vec_env: Any) -> list[dict[str, Any] | None] | None:
    envs = _dummy_envs(vec_env)
    if envs is None:
        return None
    return [env.get_state() if isinstance(env, ResumableEnv) else None for env in envs]


def _same_observation(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_observation(a[k], b[k]) for k in a)
    return np.array_equal(np.asarray(a), np.asarray(b))


def _restore_envs(model: Any, states: list[dict[str, Any] | None] | None) -> bool:
    """Rebuild the training environments; :return: whether every one of them was rebuilt exactly."""
    envs = _dummy_envs(model.env)
    if states is None or envs is None or len(envs) != len(states) or any(state is None for state in states):
        return False
    last_obs = model._last_obs
    for idx, (env, state) in enumerate(zip(envs, states, strict=True)):
        if not isinstance(env, ResumableEnv):
            return False
        obs = env.restore(state)
        if obs is None:
            continue
        if last_obs is not None and not isinstance(last_obs, dict) and not _same_observation(obs, last_obs[idx]):
            return False
    return True


# ---------------------------------------------------------------------------------------------- the dataset
def dataset_checksum(dataset: Any) -> str | None:
    """
    :param dataset: an :class:`~sb3_road.common.datasets.OfflineDataset` (or None)
    :return: a BLAKE2 digest of its arrays (observations, actions, rewards, terminals, episode ends, next
        observations), or None without a dataset
    """
    if dataset is None or not hasattr(dataset, "observations"):
        return None
    digest = hashlib.blake2b(digest_size=16)
    for name in ("observations", "actions", "rewards", "terminals", "episode_ends", "next_observations"):
        array = getattr(dataset, name, None)
        if array is None:
            continue
        array = np.ascontiguousarray(array)
        digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
        digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------- file helpers
def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _write_with(path: str, write: Callable[[Any], None], mode: str = "wb") -> None:
    with open(path, mode) as file:
        write(file)
        file.flush()
        os.fsync(file.fileno())


def checkpoint_name(offline_steps: int, online_steps: int) -> str:
    """:return: the folder name of a checkpoint; names sort in training order"""
    return f"{CHECKPOINT_PREFIX}{int(offline_steps):010d}-{int(online_steps):012d}"


def list_checkpoints(folder: str) -> list[str]:
    """
    :param folder: a folder of checkpoints
    :return: the complete checkpoints in it (those with a manifest), oldest first
    """
    if not os.path.isdir(folder):
        return []
    names = sorted(n for n in os.listdir(folder) if n.startswith(CHECKPOINT_PREFIX))
    return [os.path.join(folder, n) for n in names if os.path.isfile(os.path.join(folder, n, MANIFEST))]


def latest_checkpoint(folder: str) -> str | None:
    """
    :param folder: a folder of checkpoints
    :return: the newest complete checkpoint, or None
    """
    found = list_checkpoints(folder)
    return found[-1] if found else None


def prune_checkpoints(folder: str, keep: int = 1) -> None:
    """
    Remove all but the ``keep`` newest complete checkpoints, and leftovers of checkpoints that were being written
    when a process died.

    :param folder: a folder of checkpoints
    :param keep: how many to keep
    """
    if not os.path.isdir(folder):
        return
    for name in os.listdir(folder):
        if name.startswith(".tmp-"):
            pid = name.split("-")[-1]
            if not pid.isdigit() or not _pid_alive(int(pid)):
                shutil.rmtree(os.path.join(folder, name), ignore_errors=True)
    complete = list_checkpoints(folder)
    for path in complete[: max(len(complete) - keep, 0)]:
        shutil.rmtree(path, ignore_errors=True)
    for name in os.listdir(folder):  # folders without a manifest that are not being written are dead copies
        path = os.path.join(folder, name)
        if name.startswith(CHECKPOINT_PREFIX) and path not in complete and os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - alive, but someone else's
        return True
    return True


def checkpoint_size_estimate(model: Any, rows: int | None = None) -> int:
    """
    :param model: an SB3 algorithm
    :param rows: estimate the size with this many rows in the replay buffer (None: its filled rows)
    :return: about how many bytes a checkpoint of ``model`` takes
    """
    parameters = sum(p.numel() * p.element_size() for p in model.policy.parameters())
    size = 4 * parameters + (1 << 20)  # weights, two Adam moments, target networks, and the small files
    buffer = getattr(model, "replay_buffer", None)
    if isinstance(buffer, ReplayBuffer):
        if rows is None:
            rows = buffer.buffer_size if buffer.full else buffer.pos
        rows = min(int(rows), buffer.buffer_size)
        for name in BUFFER_FIELDS:
            array = getattr(buffer, name, None)
            if isinstance(array, np.ndarray) and array.shape[:1] == (buffer.buffer_size,):
                size += rows * array[0].nbytes
    return int(size)


# ---------------------------------------------------------------------------------------------- saving
def _buffer_state(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    if not isinstance(buffer, ReplayBuffer):
        raise CheckpointError(
            f"Checkpoints hold SB3's ReplayBuffer and sb3_road's MixedReplayBuffer, not {type(buffer).__name__}."
        )
    rows = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {"pos": np.asarray(buffer.pos), "full": np.asarray(buffer.full), "buffer_size": np.asarray(buffer.buffer_size)}
    for name in BUFFER_FIELDS:
        array = getattr(buffer, name, None)
        if isinstance(array, np.ndarray) and array.shape[:1] == (buffer.buffer_size,):
            arrays[name] = array[:rows]
    lengths = getattr(buffer, "_episode_lengths", None)
    if lengths is not None:
        arrays["_episode_lengths"] = np.asarray(lengths)
    return arrays


def save_checkpoint(
    path: str,
    model: Any,
    mixing_callback: Any = None,
    eval_envs: Iterable[gym.Env] = (),
    run_state: dict[str, Any] | None = None,
    files: dict[str, str] | None = None,
    dataset_hash: str | None = None,
) -> str:
    """
    Write a complete checkpoint of ``model`` into the folder ``path``, atomically: the folder is written under a
    temporary name next to it and renamed into place, so ``path`` is either absent or complete.

    :param path: the checkpoint folder (must not exist), e.g. ``os.path.join(run, "checkpoints",
        checkpoint_name(offline, online))``
    :param model: the SB3 algorithm (CQL, Cal-QL, SAC, TD3, TQC)
    :param mixing_callback: the :class:`~sb3_road.common.callbacks.MixingCallback` whose state to keep, or None
    :param eval_envs: other environments wrapped in :class:`ResumableEnv` whose state to keep (evaluation)
    :param run_state: picklable values of the caller, returned by :func:`load_checkpoint`
    :param files: ``{name in the checkpoint: source path}`` of files to copy in (e.g. ``progress.csv``)
    :param dataset_hash: the dataset's :func:`dataset_checksum` (computed here when None and the buffer has one)
    :return: ``path``
    """
    path = os.path.abspath(path)
    parent, name = os.path.split(path)
    if os.path.exists(path):
        raise CheckpointError(f"The checkpoint {path} already exists.")
    os.makedirs(parent, exist_ok=True)
    staging = os.path.join(parent, f".tmp-{name}-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    os.makedirs(staging)
    try:
        state_dicts, variable_names = model._get_torch_save_params()
        model_state = {
            "params": model.get_parameters(),
            "variables": {name: recursive_getattr(model, name).detach().cpu().clone() for name in variable_names},
            "attributes": {name: copy.deepcopy(getattr(model, name)) for name in MODEL_ATTRIBUTES if hasattr(model, name)},
            "class": type(model).__name__,
        }
        del state_dicts
        venv = getattr(model, "_vec_normalize_env", None)
        if venv is not None:
            model_state["vec_normalize"] = {k: copy.deepcopy(getattr(venv, k)) for k in ("obs_rms", "ret_rms", "returns")}
        _write_with(os.path.join(staging, "model.pt"), lambda f: th.save(model_state, f))

        buffer = getattr(model, "replay_buffer", None)
        if buffer is not None:
            arrays = _buffer_state(buffer)
            _write_with(os.path.join(staging, "replay_buffer.npz"), lambda f: np.savez(f, **arrays))
            if dataset_hash is None:
                dataset_hash = dataset_checksum(getattr(buffer, "dataset", None))
        if mixing_callback is not None:
            mixing = mixing_callback.state_dict()
            _write_with(os.path.join(staging, "mixing_state.json"), lambda f: f.write(json.dumps(mixing)), mode="w")

        logger = getattr(model, "_logger", None)
        extras = getattr(buffer, "checkpoint_attributes", ())  # a buffer's own sampling state (Balanced Replay's tree)
        state = {
            "buffer_extras": {name: copy.deepcopy(getattr(buffer, name)) for name in extras if hasattr(buffer, name)},
            "python": random.getstate(),
            "numpy": np.random.get_state(),
            "torch": th.get_rng_state(),
            "cuda": th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None,
            "action_space": copy.deepcopy(getattr(model.action_space, "_np_random", None)),
            "envs": _env_states(model.env),
            "eval_envs": [env.get_state() if isinstance(env, ResumableEnv) else None for env in eval_envs],
            "logger": (
                None
                if logger is None
                else {
                    "name_to_value": dict(logger.name_to_value),
                    "name_to_count": dict(logger.name_to_count),
                    "name_to_excluded": dict(logger.name_to_excluded),
                }
            ),
            "run_state": copy.deepcopy(run_state),
        }
        _write_with(os.path.join(staging, "state.pkl"), lambda f: pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL))
        for target, source in (files or {}).items():
            if os.path.isfile(source):
                shutil.copyfile(source, os.path.join(staging, target))
        manifest = {
            "version": CHECKPOINT_VERSION,
            "algorithm": type(model).__name__,
            "num_timesteps": int(model.num_timesteps),
            "offline_gradient_steps": int(getattr(model, "_n_offline_updates", 0)),
            "n_updates": int(getattr(model, "_n_updates", 0)),
            "dataset_checksum": dataset_hash,
            "files": sorted(os.listdir(staging)),
            "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        _write_with(os.path.join(staging, MANIFEST), lambda f: f.write(json.dumps(manifest, indent=1)), mode="w")
        _fsync_dir(staging)
        os.rename(staging, path)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


# ---------------------------------------------------------------------------------------------- loading
def read_manifest(path: str) -> dict[str, Any]:
    """
    :param path: a checkpoint folder
    :return: its manifest
    :raises CheckpointError: when it is not a complete checkpoint
    """
    manifest_path = os.path.join(path, MANIFEST)
    if not os.path.isfile(manifest_path):
        raise CheckpointError(f"{path} is not a complete checkpoint (it has no {MANIFEST}).")
    with open(manifest_path) as file:
        manifest = json.load(file)
    if manifest.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path} was written in checkpoint format {manifest.get('version')}; this version reads {CHECKPOINT_VERSION}."
        )
    missing = [name for name in ("model.pt", "state.pkl") if not os.path.isfile(os.path.join(path, name))]
    if missing:  # written whole or not at all, so something removed them since
        raise CheckpointError(
            f"The checkpoint {path} is damaged: it lacks {', '.join(missing)}. Remove that checkpoint folder to resume "
            "from an earlier one (or from the start when there is none)."
        )
    return manifest


def _load_buffer(buffer: ReplayBuffer, arrays: Any, path: str) -> None:
    size = int(arrays["buffer_size"])
    if size != buffer.buffer_size:
        raise CheckpointError(
            f"The checkpoint {path} holds a replay buffer of {size} rows, the model's has {buffer.buffer_size}: "
            "build the model with the checkpoint's buffer_size."
        )
    for name in BUFFER_FIELDS:
        target = getattr(buffer, name, None)
        if name not in arrays.files or not isinstance(target, np.ndarray):
            continue
        saved = arrays[name]
        if saved.shape[1:] != target.shape[1:]:
            raise CheckpointError(
                f"The checkpoint's buffer field {name} has rows of shape {saved.shape[1:]}, the model's {target.shape[1:]}."
            )
        target[: len(saved)] = saved
    buffer.pos = int(arrays["pos"])
    buffer.full = bool(arrays["full"])
    if "_episode_lengths" in arrays.files and hasattr(buffer, "_episode_lengths"):
        buffer._episode_lengths[:] = arrays["_episode_lengths"]


def check_mixing_state(path: str, mixing_callback: Any) -> None:
    """
    Check, without changing anything, that the mixing state of the checkpoint ``path`` fits ``mixing_callback``
    (the same interval, reward and strategy settings), so that a resumed run can refuse a misfit before it touches
    its folder. A checkpoint without a mixing state is :func:`load_checkpoint`'s to refuse.

    :param path: the checkpoint folder
    :param mixing_callback: the :class:`~sb3_road.common.callbacks.MixingCallback` that would load it
    :raises ValueError: naming what differs
    """
    mixing_path = os.path.join(path, "mixing_state.json")
    if os.path.isfile(mixing_path):
        with open(mixing_path) as file:
            mixing_callback.check_state_dict(json.load(file))


def load_checkpoint(
    path: str,
    model: Any,
    mixing_callback: Any = None,
    eval_envs: Iterable[gym.Env] = (),
    dataset_hash: str | None = None,
) -> dict[str, Any]:
    """
    Restore a checkpoint written by :func:`save_checkpoint` into a model built with the same configuration (same
    algorithm, networks, buffer size, dataset and environment): weights, optimizers, counters, the online buffer,
    the mixing state, the random states and the environments' states. The next ``model.learn(...,
    reset_num_timesteps=False)`` then goes on as the saved process would have.

    :param path: the checkpoint folder
    :param model: the freshly built model
    :param mixing_callback: the mixing callback to restore, or None
    :param eval_envs: the :class:`ResumableEnv` evaluation environments given to :func:`save_checkpoint`
    :param dataset_hash: the :func:`dataset_checksum` of the dataset the model now holds (computed here when None)
    :return: ``{"run_state": ..., "exact_envs": bool, "manifest": ...}``; ``exact_envs`` is False when the
        training environments could not be rebuilt (they are then reset at the next ``learn()``, and the episodes
        in progress are abandoned)
    :raises CheckpointError: for an incomplete checkpoint, another algorithm, or a dataset that changed
    """
    manifest = read_manifest(path)
    if manifest["algorithm"] != type(model).__name__:
        raise CheckpointError(f"The checkpoint {path} is of a {manifest['algorithm']}, the model a {type(model).__name__}.")
    buffer = getattr(model, "replay_buffer", None)
    if dataset_hash is None and buffer is not None:
        dataset_hash = dataset_checksum(getattr(buffer, "dataset", None))
    if manifest.get("dataset_checksum") != dataset_hash:
        raise CheckpointError(
            f"The offline dataset changed since the checkpoint {path} was written (checksum {dataset_hash} now, "
            f"{manifest.get('dataset_checksum')} then): resume with the dataset the run started with, or start a new run."
        )
    model_state = th.load(os.path.join(path, "model.pt"), map_location=model.device, weights_only=False)
    model.set_parameters(model_state["params"], exact_match=True, device=model.device)
    for name, value in model_state["variables"].items():
        recursive_setattr(model, f"{name}.data", value.to(model.device))
    for name, value in model_state["attributes"].items():
        setattr(model, name, value)
    venv = getattr(model, "_vec_normalize_env", None)
    if venv is not None and "vec_normalize" in model_state:
        for key, value in model_state["vec_normalize"].items():
            setattr(venv, key, value)
    if buffer is not None:
        with np.load(os.path.join(path, "replay_buffer.npz")) as arrays:
            _load_buffer(buffer, arrays, path)
    if mixing_callback is not None:
        mixing_path = os.path.join(path, "mixing_state.json")
        if not os.path.isfile(mixing_path):
            raise CheckpointError(f"The checkpoint {path} holds no mixing state, and the run has a mixing strategy.")
        with open(mixing_path) as file:
            mixing_callback.load_state_dict(json.load(file), resumed=True)

    with open(os.path.join(path, "state.pkl"), "rb") as file:
        state = pickle.load(file)
    for name, value in state.get("buffer_extras", {}).items():
        setattr(buffer, name, value)
    exact = _restore_envs(model, state["envs"])
    if not exact:
        warnings.warn(
            f"The training environments could not be rebuilt from {path}: they are reset, and the episodes in "
            "progress are abandoned (their transitions stay in the buffer); the run goes on, not bit for bit."
        )
        model._last_obs = None
    for env, env_state in zip(eval_envs, state["eval_envs"], strict=False):
        if isinstance(env, ResumableEnv) and env_state is not None:
            env.restore(env_state)
    # the random states last: rebuilding the environments must not change them
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    th.set_rng_state(state["torch"])
    if state["cuda"] is not None and th.cuda.is_available():
        th.cuda.set_rng_state_all(state["cuda"])
    if state["action_space"] is not None:
        model.action_space._np_random = copy.deepcopy(state["action_space"])
    logger = getattr(model, "_logger", None)
    if logger is not None and state["logger"] is not None:
        logger.name_to_value.update(state["logger"]["name_to_value"])
        logger.name_to_count.update(state["logger"]["name_to_count"])
        logger.name_to_excluded.update(state["logger"]["name_to_excluded"])
    return {"run_state": state["run_state"], "exact_envs": exact, "manifest": manifest}
