"""
One offline-to-online run, as ``sb3-road train`` does it: build the model (:func:`sb3_road.config.build_model`),
pre-train offline, fine-tune online with the mixing strategy, evaluate the normalized score every ``eval_every``
environment steps, checkpoint every ``checkpoint_every`` steps, and write the run folder.

The run folder (see ``docs/cli.md`` and ``docs/reliability.md``)::

    RUNNING               present while the run is not finished (pid, host, start time)
    config.yml            the fully resolved configuration (env, algo, dataset, mixing, seed, hyper-parameters)
    progress.csv          SB3's CSV logger: time/total_timesteps, eval/normalized_score, road/mixing_ratio, train/...
    mixing_history.csv    step,m,reward: one row per update of the mixing strategy (the step at which the interval
                          ended, the m in play during it, its reward)
    checkpoints/ckpt-*/   the last complete checkpoint (sb3_road.common.checkpoints), for --resume
    mixing_state.json     the strategy's whole state at the end
    balanced_replay.pt    with --mixing balanced-replay: the density-ratio network and its optimizer at the end
    model.zip             the final model
    events.out.tfevents.* TensorBoard logs
    summary.yml           the numbers of the final summary, the strategy the mixing spec built (mixing_strategy,
                          its repr with every argument), status: finished

The run writes into ``--out`` directly. A run that is killed leaves ``RUNNING`` and its last complete checkpoint;
``sb3-road train --resume DIR`` (:func:`train_run` with ``resume=DIR``) goes on from there and ends as the
uninterrupted run would have. Bad input is found before the folder is made, so it leaves nothing behind.
"""

import csv
import inspect
import math
import os
import re
import shutil
import socket
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import CSVOutputFormat

from sb3_road.common.checkpoints import (
    CheckpointError,
    EnvStepError,
    EnvStepGuard,
    EvaluationEnvError,
    ResumableEnv,
    check_mixing_state,
    checkpoint_name,
    checkpoint_size_estimate,
    dataset_checksum,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    read_manifest,
    save_checkpoint,
)
from sb3_road.common.guards import NonFiniteGuard, TrainingStopped, check_finite_parameters
from sb3_road.common.progress import describe
from sb3_road.common.progress import progress_bar as make_progress_bar
from sb3_road.config import OFFLINE_ALGORITHMS, BuildInfo, build_model, make_env_factory, resolve_config

RUN_FILES = ("config.yml", "progress.csv", "model.zip")
#: The marker of a run that is not finished (written at the start, removed at the end).
RUNNING = "RUNNING"
#: The folder of the run's checkpoints.
CHECKPOINTS = "checkpoints"
#: Keys a resumed run may change without ``force``.
RESUMABLE_KEYS = ("online_steps", "eval_every", "eval_episodes", "eval_envs", "checkpoint_every", "device")
#: The most environment copies an evaluation runs side by side (``eval_envs: auto``).
MAX_EVAL_ENVS = 20
#: Mixed into the evaluation seeds, so that they differ from the training environment's seed sequence.
EVAL_SEED_KEY = 10_000
#: Balanced Replay's density-ratio network and its optimizer (at the end of a run, and in each checkpoint)
BALANCED_REPLAY_STATE = "balanced_replay.pt"

#: Keys on which a fine-tuning run must agree with the pre-training run it starts from (``pretrained``).
PRETRAINED_MUST_MATCH = (
    "algo",
    "env",
    "env_kwargs",
    "dataset",
    "policy",
    "policy_kwargs",
    "gamma",
    "reward_scale",
    "reward_bias",
    "replay_buffer_kwargs",
)


@dataclass
class RunResult:
    """
    What a run produced.

    :param out: the run folder
    :param config: the resolved configuration
    :param evaluations: ``(env step, normalized score or NaN, mean return)`` of each evaluation
    :param mixing_history: ``(step, m, reward)`` of each update of the mixing strategy: the step at which the
        interval ended, the m in play during it, its reward
    :param wall_time: seconds
    """

    out: str
    config: dict[str, Any]
    evaluations: list[tuple[int, float, float]] = field(default_factory=list)
    mixing_history: list[tuple[int, float, float]] = field(default_factory=list)
    wall_time: float = 0.0
    dataset_size: int = 0

    @property
    def final_score(self) -> float:
        return self.evaluations[-1][1] if self.evaluations else math.nan

    @property
    def best_score(self) -> float:
        scores = [score for _, score, _ in self.evaluations if not math.isnan(score)]
        return max(scores) if scores else math.nan


# ---------------------------------------------------------------------------------------------- evaluation
class Evaluator:
    """
    Evaluate a policy and turn the returns into the paper's normalized score (Appendix C.1): success rate for the
    goal-reaching tasks, fraction of sub-tasks for kitchen, ``(R - ref_min) / (ref_max - ref_min)`` otherwise.

    The episodes run side by side in ``n_envs`` copies of the environment (one batched policy call per step), and the
    copies are seeded at each evaluation from the run's seed and the step (:meth:`episode_seed`): every method of one
    seed meets the same start states at the same step, and a resumed run evaluates exactly as an uninterrupted one.

    :param info: what ``build_model`` returned (environment factory, dataset, env id)
    :param n_episodes: episodes per evaluation
    :param seed: the run's seed
    :param n_envs: environment copies (``None``: ``min(n_episodes, MAX_EVAL_ENVS)``); they share the episodes
    """

    def __init__(self, info: BuildInfo, n_episodes: int, seed: int, n_envs: int | None = None) -> None:
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv

        n_envs = min(n_episodes, MAX_EVAL_ENVS) if n_envs is None else n_envs
        if not 1 <= n_envs <= n_episodes:
            raise ValueError(f"eval_envs must be between 1 and eval_episodes ({n_episodes}), got {n_envs}.")
        self.env_id = info.config["env"]
        self.dataset = info.dataset
        self.n_episodes = n_episodes
        self.seed = seed
        # a step that raises is the environment's fault, told apart from the run's own errors (EnvStepError)
        self.env = DummyVecEnv([lambda: EnvStepGuard(Monitor(info.make_env())) for _ in range(n_envs)])

    def episode_seed(self, step: int) -> int:
        """:return: the seed of the first environment copy at an evaluation at ``step`` (copy ``i`` gets ``+ i``)"""
        return int(np.random.SeedSequence([self.seed, EVAL_SEED_KEY, step]).generate_state(1)[0])

    def normalized_score(self, returns: list[float], successes: list[bool | None]) -> float:
        flags = None if any(flag is None for flag in successes) else [bool(flag) for flag in successes]
        ref_min = getattr(self.dataset, "ref_min_score", None)
        ref_max = getattr(self.dataset, "ref_max_score", None)
        try:
            from sb3_road.envs.scores import normalized_score

            return float(normalized_score(self.env_id, returns, flags, ref_min, ref_max))
        except ImportError:  # pragma: no cover - sb3_road.envs is part of the package
            pass
        except ValueError:
            if self.dataset is None or not self.dataset.has_reference_scores:
                return math.nan
        return float(np.mean(self.dataset.normalized_score(np.asarray(returns))))

    def __call__(self, model: Any, step: int | None = None) -> tuple[float, float, float | None]:
        """
        :param model: the policy's algorithm
        :param step: the step of this evaluation (``None``: ``model.num_timesteps``), which seeds its episodes
        :return: ``(normalized score, mean return, success rate or None)``
        """
        from stable_baselines3.common.evaluation import evaluate_policy

        self.env.seed(self.episode_seed(int(model.num_timesteps) if step is None else step))
        successes: list[bool | None] = []

        def record(local_vars: dict[str, Any], _globals: dict[str, Any]) -> None:
            if local_vars["done"]:
                info = local_vars["info"]
                successes.append(info.get("is_success", info.get("success")))

        try:
            returns, _ = evaluate_policy(
                model,
                self.env,
                n_eval_episodes=self.n_episodes,
                deterministic=True,
                return_episode_rewards=True,
                callback=record,
            )
        except EnvStepError as error:
            raise EvaluationEnvError(f"the evaluation {str(error).removeprefix('the ')}") from error.__cause__
        returns = [float(r) for r in returns]
        known = [flag for flag in successes if flag is not None]
        success_rate = float(np.mean(known)) if known and len(known) == len(successes) else None
        return self.normalized_score(returns, successes), float(np.mean(returns)), success_rate

    def close(self) -> None:
        self.env.close()


class EvalAndProgressCallback(BaseCallback):
    """
    Evaluate every ``eval_every`` environment steps (logging ``eval/normalized_score``, ``eval/mean_reward`` and
    ``eval/success_rate``), and show a progress bar with the current mixing ratio and the last normalized score.

    :param evaluator: the :class:`Evaluator`
    :param eval_every: environment steps between two evaluations (0: only at the end)
    :param total_timesteps: the phase's environment steps (for the bar)
    :param result: where the evaluations are kept
    :param progress_bar: show the bar
    :param on_evaluation: called as ``on_evaluation(step, normalized score, mixing ratio or None)`` after each evaluation
    """

    def __init__(
        self,
        evaluator: Evaluator,
        eval_every: int,
        total_timesteps: int,
        result: RunResult,
        progress_bar: bool = True,
        on_evaluation: Callable[[int, float, float | None], None] | None = None,
    ) -> None:
        super().__init__(verbose=0)
        self.on_evaluation = on_evaluation
        self.evaluator = evaluator
        self.eval_every = eval_every
        self.total = total_timesteps
        self.result = result
        self.progress_bar = progress_bar
        self.bar: Any = None
        self._last_eval_step = -1
        self._start = 0

    def evaluate(self) -> float:
        step = int(self.model.num_timesteps)
        score, mean_return, success_rate = self.evaluator(self.model)
        self._last_eval_step = step
        if not math.isnan(score):
            self.logger.record("eval/normalized_score", score)
        self.logger.record("eval/mean_reward", mean_return)
        if success_rate is not None:
            self.logger.record("eval/success_rate", success_rate)
        self.logger.record("time/total_timesteps", step)
        self.logger.dump(step=step)
        if self.result.evaluations and self.result.evaluations[-1][0] == step:
            self.result.evaluations.pop()
        self.result.evaluations.append((step, score, mean_return))
        self._update_postfix()
        if self.on_evaluation is not None:
            self.on_evaluation(step, score, self._mixing_ratio())
        return score

    def _mixing_ratio(self) -> float | None:
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is None or getattr(buffer, "mode", "mixed") != "mixed":
            return None
        return float(buffer.offline_fraction)

    def _update_postfix(self) -> None:
        if self.bar is None:
            return
        score = self.result.evaluations[-1][1] if self.result.evaluations else None
        self.bar.set_description(describe("online fine-tuning", self._mixing_ratio(), score), refresh=False)

    def _on_training_start(self) -> None:
        self._start = int(self.model.num_timesteps)
        if self.progress_bar:
            self.bar = make_progress_bar(self.total, describe("online fine-tuning", self._mixing_ratio()))
            self._update_postfix()

    def _on_step(self) -> bool:
        step = int(self.model.num_timesteps)
        if self.bar is not None:
            self.bar.update(step - self._start - self.bar.n)
            if step % 100 == 0:
                self._update_postfix()
        if self.eval_every > 0 and step % self.eval_every == 0 and step != self._last_eval_step:
            self.evaluate()
        # with train_freq=(1, "episode") SB3 would finish the episode past the budget: stop at it exactly (with step
        # rollouts SB3 stops there itself, after the step's gradient steps)
        if step - self._start < self.total or not self._collects_whole_episodes():
            return True
        self._keep_last_step()
        return False

    def _keep_last_step(self) -> None:
        """
        SB3's ``collect_rollouts`` stores a step's transition (and counts and logs an episode that ends there) after
        the callbacks, and not at all when one of them stops training: do it here, so that stopping at the budget
        loses no transition (these are the lines that follow ``callback.on_step()`` in SB3 2.9's loop).
        """
        model, found = self.model, self.locals
        if not all(key in found for key in ("replay_buffer", "buffer_actions", "new_obs", "rewards", "dones", "infos")):
            return
        model._update_info_buffer(found["infos"], found["dones"])
        model._store_transition(
            found["replay_buffer"], found["buffer_actions"], found["new_obs"], found["rewards"], found["dones"], found["infos"]
        )
        model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
        model._on_step()
        log_interval = found.get("log_interval")
        for done in found["dones"]:
            if done:
                model._episode_num += 1
                if log_interval is not None and model._episode_num % log_interval == 0:
                    model.dump_logs()

    def _collects_whole_episodes(self) -> bool:
        train_freq = getattr(self.model, "train_freq", None)
        return getattr(getattr(train_freq, "unit", None), "value", None) == "episode"

    def _on_training_end(self) -> None:
        if self._last_eval_step != int(self.model.num_timesteps):
            self.evaluate()
        if self.bar is not None:
            self.bar.refresh()
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------------------------------- the run folder
def _replace_atomically(path: str, write: Callable[[Any], None], mode: str = "w") -> None:
    """Write ``path`` under a temporary name and rename it into place: a reader sees the old or the new file."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, mode, newline="" if "b" not in mode else None) as file:
        write(file)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)


def _write_yaml(path: str, content: dict[str, Any]) -> None:
    _replace_atomically(path, lambda file: yaml.safe_dump(content, file, sort_keys=True))


def _write_history(path: str, history: list[tuple[int, float, float]]) -> None:
    def write(file: Any) -> None:
        writer = csv.writer(file)
        writer.writerow(["step", "m", "reward"])
        writer.writerows([int(step), float(m), float(reward)] for step, m, reward in history)

    _replace_atomically(path, write)


def is_run_dir(path: str) -> bool:
    """:return: whether ``path`` holds a finished run (``config.yml``, ``progress.csv``, ``model.zip``, no ``RUNNING``)"""
    return all(os.path.isfile(os.path.join(path, name)) for name in RUN_FILES) and not is_unfinished_run(path)


def is_unfinished_run(path: str) -> bool:
    """:return: whether ``path`` holds a run that started and did not finish (``config.yml`` and ``RUNNING``)"""
    return os.path.isfile(os.path.join(path, "config.yml")) and os.path.isfile(os.path.join(path, RUNNING))


def check_out_dir(out: str) -> None:
    """
    :param out: the run folder to write
    :raises ValueError: when it exists and is not empty
    """
    if os.path.isfile(out):
        raise ValueError(f"--out {out} is a file; choose a folder (a new or an empty one).")
    if os.path.isdir(out) and os.listdir(out):
        hint = " (it holds a run: continue it with --resume)" if is_run_dir(out) or is_unfinished_run(out) else ""
        raise ValueError(f"--out {out} already exists and is not empty{hint}; choose another folder.")
    parent = os.path.dirname(os.path.abspath(out))
    while parent != os.path.dirname(parent):  # up to the root: a run inside another run's folder mixes the two
        if os.path.isfile(parent):
            raise ValueError(f"--out {out} cannot be written: {parent} is a file, not a folder.")
        if is_run_dir(parent) or is_unfinished_run(parent):
            raise ValueError(f"--out {out} is inside the run folder {parent}; choose a folder outside it.")
        parent = os.path.dirname(parent)


def check_resume_dir(path: str) -> None:
    """
    :param path: the folder given to ``--resume``
    :raises ValueError: when it is neither a finished nor an unfinished run folder
    """
    if not os.path.isdir(path):
        raise ValueError(f"--resume {path}: no such folder.")
    if not (is_run_dir(path) or is_unfinished_run(path)):
        missing = [name for name in RUN_FILES if not os.path.isfile(os.path.join(path, name))]
        raise ValueError(
            f"--resume {path} is not a run folder: it lacks {', '.join(missing)} and has no {RUNNING} marker "
            "(as `sb3-road train` writes)."
        )


def running_pid(out: str) -> int | None:
    """
    :param out: a run folder
    :return: the pid of the process of this host that the ``RUNNING`` marker of ``out`` names, when it is alive and
        not this process; else None (no marker, another host's, or a process that a kill ended)
    """
    path = os.path.join(out, RUNNING)
    if not os.path.isfile(path):
        return None
    with open(path) as file:
        fields = dict(line.split(" ", 1) for line in file.read().splitlines() if " " in line)
    pid, host = fields.get("pid", "").strip(), fields.get("host", "").strip()
    if host != socket.gethostname() or not pid.isdigit() or int(pid) == os.getpid():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return None
    except PermissionError:  # pragma: no cover - alive, another user's
        pass
    return int(pid)


def _check_not_running(out: str) -> None:
    """
    :raises ValueError: when the ``RUNNING`` marker of ``out`` names a process of this host that is still alive
    """
    pid = running_pid(out)
    if pid is not None:
        raise ValueError(f"--resume {out}: the run is still running (pid {pid} on this host); stop it first, or wait for it.")


def _remove_dead_staging(out: str) -> None:
    """Remove the hidden staging folders (``.NAME.tmp-PID-MS``) that earlier versions left when killed."""
    parent, name = os.path.split(os.path.abspath(out))
    if not os.path.isdir(parent):
        return
    for entry in os.listdir(parent):
        if entry.startswith(f".{name}.tmp-"):
            pid = entry[len(name) + 6 :].split("-")[0]
            if pid.isdigit() and int(pid) != os.getpid():
                try:
                    os.kill(int(pid), 0)
                    continue  # still running
                except ProcessLookupError:
                    pass
                except PermissionError:  # pragma: no cover
                    continue
            shutil.rmtree(os.path.join(parent, entry), ignore_errors=True)


_PARTIAL_FILE = re.compile(r"(\.tmp-(?P<a>\d+)$)|(^\.model-(?P<b>\d+)\.zip$)|(^\.write-test-(?P<c>\d+)$)")


def _remove_dead_partial_files(out: str) -> None:
    """Remove the files that a killed process of this run was writing (``NAME.tmp-PID``, ``.model-PID.zip``)."""
    if not os.path.isdir(out):
        return
    for name in os.listdir(out):
        match = _PARTIAL_FILE.search(name)
        if match is None:
            continue
        pid = int(match.group("a") or match.group("b") or match.group("c"))
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue  # a live process of the same pid number: leave it
        except ProcessLookupError:
            pass
        except PermissionError:  # pragma: no cover
            continue
        path = os.path.join(out, name)
        shutil.rmtree(path, ignore_errors=True) if os.path.isdir(path) else os.remove(path)


def _make_out_dir(out: str, model: Any, checkpoint_every: int, online_steps: int) -> bool:
    """
    Make the run folder and check, before any training, that it can be written and that its disk has room for the
    checkpoints.

    :return: whether the folder was made here
    :raises ValueError: when it cannot be written or its disk is too full
    """
    made = not os.path.isdir(out)
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".write-test-{os.getpid()}")
        with open(probe, "w") as file:
            file.write("ok")
        os.remove(probe)
    except OSError as error:
        reason = error.strerror or error
        raise ValueError(f"--out {out} cannot be written ({reason}); choose a folder you can write to.") from error
    # the final checkpoint always, and while checkpointing, the new one next to the old one
    need = checkpoint_size_estimate(model, rows=online_steps) * (2 if checkpoint_every > 0 else 1) + (64 << 20)
    free = shutil.disk_usage(out).free
    if free < need:
        if made:
            shutil.rmtree(out, ignore_errors=True)
        raise ValueError(
            f"--out {out}: its disk has {free / 2**20:.0f} MiB free, and the run's checkpoints need about "
            f"{need / 2**20:.0f} MiB; free some space or choose a folder on another disk."
        )
    return made


class AppendingCSVOutputFormat(CSVOutputFormat):
    """
    SB3's CSV output, continuing an existing ``progress.csv`` (a resumed run) instead of truncating it. It keeps
    SB3's behaviour of rewriting the header when new keys appear.

    :param filename: the CSV file
    """

    def __init__(self, filename: str) -> None:  # not CSVOutputFormat.__init__, which truncates the file
        self.separator, self.quotechar = ",", '"'
        if os.path.isfile(filename) and os.path.getsize(filename) > 0:
            self.file = open(filename, "r+")  # closed by Logger.close()
            self.keys = next(csv.reader([self.file.readline()]))
            self.file.seek(0, os.SEEK_END)
        else:
            self.file = open(filename, "w+")
            self.keys = []


def _make_logger(out: str, max_q: float | None) -> Any:
    from stable_baselines3.common.logger import Logger, make_output_format

    formats: list[Any] = [AppendingCSVOutputFormat(os.path.join(out, "progress.csv"))]
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401

        formats.append(make_output_format("tensorboard", out))
    except ImportError:
        warnings.warn("tensorboard is not installed: the run writes progress.csv only (pip install tensorboard).")
    formats.append(NonFiniteGuard(max_q))  # last: the row that shows the divergence is written first
    return Logger(folder=out, output_formats=formats)


class _Determinism:
    """``deterministic: true``: deterministic torch algorithms and one thread, for the time of the run."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    def __enter__(self) -> "_Determinism":
        if self.enabled:
            self._previous = (th.are_deterministic_algorithms_enabled(), th.get_num_threads())
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            th.use_deterministic_algorithms(True)
            th.backends.cudnn.benchmark = False
            th.set_num_threads(1)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.enabled:
            th.use_deterministic_algorithms(self._previous[0])
            th.set_num_threads(self._previous[1])


class _RolloutStartGuard(BaseCallback):
    """
    At each rollout's start, after the previous ``train()``: check the statistics it logged (NaN, inf,
    ``max_q``) before the diverged policy acts, and checkpoint when the online phase crosses a multiple of
    ``every`` environment steps (the state from which a resumed ``learn()`` goes on exactly).
    """

    def __init__(self, every: int, save: Callable[[], Any], last_step: int, guard: NonFiniteGuard) -> None:
        super().__init__(verbose=0)
        self.every, self.save, self.last_step, self.guard = every, save, last_step, guard

    def _on_rollout_start(self) -> None:
        step = int(self.model.num_timesteps)
        self.guard.check(self.logger.name_to_value, step)
        if self.every > 0 and step // self.every > self.last_step // self.every:
            self.save()
            self.last_step = step

    def _on_step(self) -> bool:
        return True


def restore_run_folder(checkpoint: str, out: str) -> str:
    """
    Make a run folder from a checkpoint folder alone (for instance the copy that Ray Tune hands a restarted trial),
    so that ``train_run(resume=out)`` goes on from that checkpoint. A checkpoint holds the run's ``config.yml``,
    ``progress.csv`` and ``mixing_history.csv`` as they stood.

    :param checkpoint: a complete checkpoint folder, under any name
    :param out: the run folder to make (must not exist, or be empty)
    :return: ``out``
    :raises CheckpointError: when ``checkpoint`` is not a complete checkpoint of a run
    """
    manifest = read_manifest(checkpoint)
    if not os.path.isfile(os.path.join(checkpoint, "config.yml")):
        raise CheckpointError(f"The checkpoint {checkpoint} holds no config.yml: it was not written by a run (train_run).")
    check_out_dir(out)
    folder = os.path.join(out, CHECKPOINTS)
    os.makedirs(folder, exist_ok=True)
    shutil.copytree(
        checkpoint, os.path.join(folder, checkpoint_name(manifest["offline_gradient_steps"], manifest["num_timesteps"]))
    )
    for name in ("config.yml", "progress.csv", "mixing_history.csv"):
        if os.path.isfile(os.path.join(checkpoint, name)):
            shutil.copyfile(os.path.join(checkpoint, name), os.path.join(out, name))
    with open(os.path.join(out, RUNNING), "w") as file:
        file.write(f"restored from {os.path.abspath(checkpoint)}\n")
    return out


# ---------------------------------------------------------------------------------------------- pre-trained models
def _pretrained_source(path: str) -> tuple[str, dict[str, Any] | None]:
    """:return: the model zip of ``path`` (a run folder or a zip) and the run's config.yml (None for a bare zip)"""
    if os.path.isdir(path):
        zip_path = os.path.join(path, "model.zip")
        config_path = os.path.join(path, "config.yml")
        if not os.path.isfile(zip_path):
            raise ValueError(f"pretrained={path!r} is a folder without model.zip; give a finished pre-training run folder.")
        saved = None
        if os.path.isfile(config_path):
            with open(config_path) as file:
                saved = yaml.safe_load(file)
        return zip_path, saved
    if os.path.isfile(path) and path.endswith(".zip"):
        return path, None
    raise ValueError(f"pretrained={path!r}: no such run folder or model .zip.")


def load_pretrained(model: Any, path: str, config: dict[str, Any]) -> int:
    """
    Start a fine-tuning run from a saved pre-training run, so that several fine-tuning runs (one per mixing
    strategy, say) share one offline pre-training. Everything that pre-training learned is copied: the networks,
    their optimizers' states, the entropy coefficient and the Lagrange multiplier (``log_alpha_prime``), and the
    counters of gradient steps. The online state (replay buffer, environment steps) starts fresh.

    :param model: the freshly built model of the fine-tuning run
    :param path: the pre-training run folder (``sb3-road train ... --online-steps 0``) or its ``model.zip``
    :param config: the fine-tuning run's resolved configuration; with a run folder, the keys of
        :data:`PRETRAINED_MUST_MATCH` must equal the pre-training run's
    :return: the number of offline gradient steps the pre-trained model has done
    :raises ValueError: when the two runs do not fit together
    """
    from stable_baselines3.common.save_util import load_from_zip_file, recursive_setattr

    zip_path, saved = _pretrained_source(path)
    if saved is not None:
        defaults = {
            name: parameter.default
            for name, parameter in inspect.signature(type(model).__init__).parameters.items()
            if parameter.default is not inspect.Parameter.empty
        }

        def effective(values: dict[str, Any], key: str) -> Any:
            return _plain_value(values.get(key, defaults.get(key)))

        differ = [key for key in PRETRAINED_MUST_MATCH if effective(saved, key) != effective(config, key)]
        if differ:
            details = "; ".join(f"{key}: {saved.get(key)!r} there, {config.get(key)!r} here" for key in differ)
            raise ValueError(f"pretrained={path!r} was trained with other settings ({details}); use the same values.")
    data, params, variables = load_from_zip_file(zip_path, device=model.device)
    if data is None or params is None:
        raise ValueError(f"pretrained={path!r}: {zip_path} holds no model parameters.")
    if int(data.get("num_timesteps", 0)) > 0:
        raise ValueError(
            f"pretrained={path!r} has already fine-tuned {data['num_timesteps']} online steps; give a pre-training run "
            "(made with --online-steps 0)."
        )
    try:
        model.set_parameters(params, exact_match=True, device=model.device)
    except (RuntimeError, ValueError) as error:
        raise ValueError(f"pretrained={path!r} does not fit this model (other networks or spaces?): {error}") from error
    for name, value in (variables or {}).items():
        recursive_setattr(model, f"{name}.data", value.data)
    model._n_updates = int(data.get("_n_updates", 0))
    model._n_offline_updates = int(data.get("_n_offline_updates", 0))
    return model._n_offline_updates


def _plain_value(value: Any) -> Any:
    """Compare configs as YAML reads them back (tuples are lists, missing dicts are empty)."""
    if value is None:
        return None
    return yaml.safe_load(yaml.safe_dump(value)) or None


# ---------------------------------------------------------------------------------------------- the run
def train_run(
    config: "dict[str, Any] | str | None" = None,
    overrides: dict[str, Any] | None = None,
    env_id: str | None = None,
    out: str = "runs/run",
    resume: str | None = None,
    force: bool = False,
    progress_bar: bool = True,
    verbose: int = 0,
    on_checkpoint: "Callable[[str, RunResult], None] | None" = None,
    on_evaluation: "Callable[[int, float, float | None], None] | None" = None,
) -> RunResult:
    """
    Pre-train offline, fine-tune online, evaluate, checkpoint, and write the run folder.

    :param config: a configuration dict or YAML path (flat or rl-zoo3 layout), or None
    :param overrides: keys that replace the configuration's
    :param env_id: the environment id
    :param out: the run folder (must not exist, or be empty); ignored with ``resume``
    :param resume: a run folder to continue with its own ``config.yml``: an unfinished one (killed, or stopped by a
        guard) goes on from its last checkpoint (from the start when it has none) and ends as the uninterrupted run
        would have; a finished one goes on from its final checkpoint up to a larger ``online_steps``.
    :param force: with ``resume``, accept overrides of keys other than :data:`RESUMABLE_KEYS` (the resumed run is
        then not the saved run)
    :param progress_bar: show progress bars
    :param verbose: verbosity of the model
    :param on_checkpoint: called as ``on_checkpoint(checkpoint_folder, result)`` after each checkpoint is complete
        (for a sweep's trial checkpoints)
    :param on_evaluation: called as ``on_evaluation(step, normalized score, mixing ratio or None)`` after each
        evaluation (a sweep reports them to Ray Tune)
    :return: the :class:`RunResult`
    """
    start_time = time.time()
    finished_before = False
    if resume is not None:
        check_resume_dir(resume)
        out = resume
        try:
            with open(os.path.join(resume, "config.yml")) as file:
                saved = yaml.safe_load(file)
        except yaml.YAMLError as error:
            raise ValueError(
                f"--resume {resume}: its config.yml does not parse ({' '.join(str(error).split())}); the run folder is "
                "damaged. Restore config.yml (a checkpoint's copy under checkpoints/ will do), or start a new run."
            ) from error
        if not isinstance(saved, dict):
            raise ValueError(f"--resume {resume}: its config.yml holds no configuration; the run folder is damaged.")
        changed = sorted(
            key for key, value in (overrides or {}).items() if key not in RESUMABLE_KEYS and saved.get(key) != value
        )
        if changed and not force:
            raise ValueError(
                f"--resume continues the saved run; it cannot change {', '.join(changed)} "
                "(give --force to resume with the new values anyway)."
            )
        if changed:
            warnings.warn(f"--force: the resumed run changes {', '.join(changed)}; it is no longer the saved run.")
        config, env_id = saved, None
        finished_before = is_run_dir(resume)
    else:
        check_out_dir(out)
    resolved = resolve_config(config, overrides, env_id)
    with _Determinism(bool(resolved["deterministic"])):
        hooks = (on_checkpoint, on_evaluation)
        return _run(resolved, out, resume is not None, finished_before, progress_bar, verbose, hooks, start_time)


def _run(
    resolved: dict[str, Any],
    out: str,
    resuming: bool,
    finished_before: bool,
    progress_bar: bool,
    verbose: int,
    hooks: "tuple[Callable[[str, RunResult], None] | None, Callable[[int, float, float | None], None] | None]",
    start_time: float,
) -> RunResult:
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.monitor import Monitor

    from sb3_road.common.callbacks import BalancedReplayCallback, MixingCallback

    on_checkpoint, on_evaluation = hooks
    make_env = make_env_factory(resolved["env"], resolved["env_kwargs"])
    model, callbacks, info = build_model(resolved, env=ResumableEnv(Monitor(make_env())), verbose=verbose)
    resolved = info.config
    mixing_callback = next((callback for callback in callbacks if isinstance(callback, MixingCallback)), None)
    balanced_replay = next((callback for callback in callbacks if isinstance(callback, BalancedReplayCallback)), None)
    if mixing_callback is not None:  # its checks of the buffer and the reward, before any folder is made
        model.set_logger(Logger(folder=None, output_formats=[]))
        mixing_callback.init_callback(model)
    dataset_hash = dataset_checksum(info.dataset)
    every = int(resolved["checkpoint_every"])
    checkpoints = os.path.join(out, CHECKPOINTS)
    checkpoint = latest_checkpoint(checkpoints) if resuming else None
    if resuming:
        _check_not_running(out)
    if checkpoint is not None:
        manifest = read_manifest(checkpoint)
        if finished_before and manifest["num_timesteps"] >= resolved["online_steps"]:
            raise ValueError(
                f"The run already has {manifest['num_timesteps']} online steps (online_steps={resolved['online_steps']}): "
                "give a larger --online-steps to continue it."
            )
        if manifest.get("dataset_checksum") != dataset_hash:
            raise ValueError(
                f"--resume {out}: the offline dataset {resolved['dataset']!r} changed since the run's checkpoint was "
                "written (its checksum differs); resume with the dataset the run started with, or start a new run."
            )
        if mixing_callback is not None:  # a strategy built otherwise (even with --force) leaves the folder as it was
            try:
                check_mixing_state(checkpoint, mixing_callback)
            except ValueError as error:
                raise ValueError(f"--resume {out}: {error}") from error
    elif finished_before:
        raise ValueError(f"--resume {out}: the run has no checkpoint to continue from ({CHECKPOINTS}/ is empty).")

    if checkpoint is None and resolved["pretrained"] is not None:  # before the folder is made: a misfit leaves nothing
        done = load_pretrained(model, resolved["pretrained"], resolved)
        if done > resolved["offline_steps"]:
            raise ValueError(
                f"pretrained={resolved['pretrained']!r} did {done} offline steps, more than offline_steps="
                f"{resolved['offline_steps']}; set offline_steps={done}."
            )

    _remove_dead_staging(out)
    _remove_dead_partial_files(out)
    _make_out_dir(out, model, every, resolved["online_steps"])
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    marker = f"pid {os.getpid()}\nhost {socket.gethostname()}\nstarted {started}\n"
    _replace_atomically(os.path.join(out, RUNNING), lambda file: file.write(marker))
    if checkpoint is None and resuming:
        # killed before its first checkpoint: start again from nothing, in the same folder
        for name in os.listdir(out):
            if name not in (RUNNING, "config.yml"):
                path = os.path.join(out, name)
                shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    _write_yaml(os.path.join(out, "config.yml"), resolved)
    for name in ("progress.csv", "mixing_history.csv"):
        if checkpoint is not None:  # the logs as they stood at the checkpoint: no row lost or written twice
            source = os.path.join(checkpoint, name)
            if os.path.isfile(source):
                _replace_atomically(os.path.join(out, name), lambda file, s=source: file.write(open(s).read()))
    model.set_logger(_make_logger(out, resolved.get("max_q")))

    result = RunResult(out=os.path.abspath(out), config=resolved, dataset_size=len(info.dataset))
    eval_envs = resolved.get("eval_envs", "auto")
    evaluator = Evaluator(info, resolved["eval_episodes"], resolved["seed"], None if eval_envs == "auto" else eval_envs)
    # wall_time: seconds of the earlier processes of this run, up to their last checkpoint
    run_state: dict[str, Any] = {"start_evaluated": False, "last_eval_step": -1, "last_checkpoint_step": 0, "wall_time": 0.0}
    if checkpoint is not None:
        try:
            restored = load_checkpoint(checkpoint, model, mixing_callback, (), dataset_hash)
        except (RuntimeError, KeyError) as error:  # e.g. other network sizes after --force
            raise CheckpointError(
                f"The checkpoint {checkpoint} does not fit the model of this configuration: {_first_line(error)}"
            ) from error
        run_state.update(restored["run_state"])
        result.evaluations = list(run_state["evaluations"])
        balanced_replay_state = os.path.join(checkpoint, BALANCED_REPLAY_STATE)
        if balanced_replay is not None and os.path.isfile(balanced_replay_state):
            balanced_replay.load_state(balanced_replay_state)
    earlier_wall_time = float(run_state["wall_time"])
    monitor = EvalAndProgressCallback(evaluator, resolved["eval_every"], 0, result, progress_bar, on_evaluation)
    monitor.init_callback(model)
    monitor._last_eval_step = run_state["last_eval_step"]

    def save() -> str:
        run_state["wall_time"] = earlier_wall_time + time.time() - start_time
        if balanced_replay is not None:  # copied into the checkpoint with the logs
            balanced_replay.save_state(os.path.join(out, BALANCED_REPLAY_STATE))
        return _save_run_checkpoint(out, model, mixing_callback, result, run_state, monitor, dataset_hash, on_checkpoint)

    try:
        _pretrain(model, resolved, every, save, progress_bar)
        if not run_state["start_evaluated"]:
            try:
                monitor.evaluate()  # the score after offline pre-training, at online step 0
            except EvaluationEnvError as error:
                save()  # the pre-training is not lost (no online step is under way: a consistent point)
                raise TrainingStopped(
                    f"{error} after pre-training. Fix the environment, then continue with `sb3-road train --resume {out}`"
                ) from error
            run_state["start_evaluated"] = True
            if every > 0:
                save()  # the end of pre-training
        remaining = resolved["online_steps"] - int(model.num_timesteps)
        if remaining > 0:
            monitor.total = remaining
            guard = next(f for f in model.logger.output_formats if isinstance(f, NonFiniteGuard))
            periodic = _RolloutStartGuard(every, save, run_state["last_checkpoint_step"], guard)
            fresh = int(model.num_timesteps) == 0 and model._last_obs is None
            try:
                run_callbacks = CallbackList([*callbacks, monitor, periodic])
                model.learn(remaining, callback=run_callbacks, reset_num_timesteps=fresh, log_interval=1)
            except EvaluationEnvError as error:
                # raised inside a step's callbacks: SB3 has counted the step but not stored its transition yet, so
                # no checkpoint is written here; the run goes on from its last one, which the handler below names
                raise TrainingStopped(
                    f"{error} at online step {model.num_timesteps}. Fix the environment, then continue with "
                    f"`sb3-road train --resume {out}`"
                ) from error
            except EnvStepError as error:
                path = save()
                raise TrainingStopped(
                    f"{error} at online step {model.num_timesteps}; a checkpoint was written to {path} before exiting. "
                    f"Fix the environment, then continue with `sb3-road train --resume {out}`."
                ) from error
    except TrainingStopped as error:
        if not isinstance(error.__cause__, EnvStepError) or isinstance(error.__cause__, EvaluationEnvError):
            last = latest_checkpoint(checkpoints)
            kept = f"the last good checkpoint is {last}" if last else "no checkpoint was written yet"
            error.args = (f"{error}; the run stopped and {kept}.",)
        raise
    finally:
        evaluator.close()

    result.mixing_history = list(mixing_callback.history) if mixing_callback is not None else []
    partial = os.path.join(out, f".model-{os.getpid()}.zip")
    model.save(partial)
    os.replace(partial, os.path.join(out, "model.zip"))
    if mixing_callback is not None:
        mixing_callback.save_mixing_state(os.path.join(out, "mixing_state.json"))
    save()  # the final state (Balanced Replay's too), so that --resume can extend the run with its replay buffer
    model.logger.close()
    result.wall_time = earlier_wall_time + time.time() - start_time
    _write_yaml(
        os.path.join(out, "summary.yml"),
        {
            "status": "finished",
            "final_normalized_score": _number(result.final_score),
            "best_normalized_score": _number(result.best_score),
            "online_steps": int(model.num_timesteps),
            "offline_steps": int(getattr(model, "_n_offline_updates", 0)),
            "final_mixing_ratio": None if not result.mixing_history else float(result.mixing_history[-1][1]),
            # the strategy that the spec built, with every argument (ROAD's bonus too, whichever default was in force)
            "mixing_strategy": None if mixing_callback is None else repr(mixing_callback.strategy),
            "wall_time_s": round(result.wall_time, 1),
        },
    )
    os.remove(os.path.join(out, RUNNING))
    return result


def _pretrain(model: Any, resolved: dict[str, Any], every: int, save: Callable[[], Any], progress_bar: bool) -> None:
    """Offline pre-training up to ``offline_steps``, with a checkpoint at every multiple of ``every`` gradient steps."""
    target = int(resolved["offline_steps"]) if resolved["algo"] in OFFLINE_ALGORITHMS else 0
    done = int(getattr(model, "_n_offline_updates", 0))
    if done >= target:
        return
    if every <= 0 or (done // every + 1) * every >= target:
        model.pretrain(target - done, progress_bar=progress_bar)
        return
    bar = None
    if progress_bar:
        bar = make_progress_bar(target, describe("offline pre-training", 1.0), initial=done)
    while done < target:
        step = min(target, (done // every + 1) * every)
        model.pretrain(step - done)  # identical weights to one call: the same gradient steps in the same order
        if bar is not None:
            bar.update(step - done)
        done = step
        if done < target:
            save()
    if bar is not None:
        bar.close()


def _save_run_checkpoint(
    out: str,
    model: Any,
    mixing_callback: Any,
    result: RunResult,
    run_state: dict[str, Any],
    monitor: "EvalAndProgressCallback",
    dataset_hash: str | None,
    on_checkpoint: "Callable[[str, RunResult], None] | None",
) -> str:
    folder = os.path.join(out, CHECKPOINTS)
    path = os.path.join(folder, checkpoint_name(getattr(model, "_n_offline_updates", 0), model.num_timesteps))
    if os.path.isdir(path):
        return path  # this very state is already saved
    check_finite_parameters(model)
    need = int(1.2 * checkpoint_size_estimate(model)) + (16 << 20)
    free = shutil.disk_usage(out).free
    if free < need:
        raise TrainingStopped(
            f"The disk of {out} has {free / 2**20:.0f} MiB free and the next checkpoint needs about {need / 2**20:.0f} MiB"
        )
    history = list(mixing_callback.history) if mixing_callback is not None else []
    _write_history(os.path.join(out, "mixing_history.csv"), history)
    run_state.update(
        evaluations=list(result.evaluations),
        last_eval_step=int(monitor._last_eval_step),
        last_checkpoint_step=int(model.num_timesteps),
    )
    try:
        _write_checkpoint(path, model, mixing_callback, run_state, out, dataset_hash)
    except OSError as error:  # the disk filled up after all, or the folder went away: the older checkpoint stays
        last = latest_checkpoint(folder)
        raise TrainingStopped(
            f"Could not write the checkpoint {path} ({error.strerror or error}); the last complete checkpoint is {last}"
        ) from error
    prune_checkpoints(folder, keep=1)
    if on_checkpoint is not None:
        on_checkpoint(path, result)
    return path


def _write_checkpoint(
    path: str,
    model: Any,
    mixing_callback: Any,
    run_state: dict[str, Any],
    out: str,
    dataset_hash: str | None,
) -> None:
    save_checkpoint(
        path,
        model,
        mixing_callback,
        run_state=run_state,
        files={
            name: os.path.join(out, name)
            for name in ("config.yml", "progress.csv", "mixing_history.csv", BALANCED_REPLAY_STATE)
        },
        dataset_hash=dataset_hash,
    )


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def _number(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


def format_summary(result: RunResult) -> str:
    """:return: the one-screen summary that ``sb3-road train`` prints"""
    config = result.config
    lines = [
        f"run folder     {result.out}",
        f"task           {config['env']}  (dataset {config['dataset']}, {result.dataset_size} transitions)",
        f"algorithm      {config['algo']}  mixing {config['mixing']}  seed {config['seed']}",
        f"steps          {config['offline_steps']} offline gradient steps, {config['online_steps']} online env steps",
    ]
    if result.evaluations:
        first = result.evaluations[0][1]
        start = "after offline" if config["offline_steps"] > 0 else "at start"
        lines.append(
            f"normalized     {start} {first:.3f} -> final {result.final_score:.3f} (best {result.best_score:.3f}, "
            f"{len(result.evaluations)} evaluations of {config['eval_episodes']} episodes)"
        )
    if result.mixing_history:
        ratios = [m for _, m, _ in result.mixing_history]
        values, counts = np.unique(np.round(ratios, 3), return_counts=True)
        share = ", ".join(f"{v:g}: {c}" for v, c in zip(values, counts, strict=True))
        lines.append(f"mixing ratio   last {ratios[-1]:g}; choices {share}")
    lines.append(f"wall time      {result.wall_time:.1f} s")
    lines.append("files          config.yml progress.csv mixing_history.csv model.zip summary.yml (+ TensorBoard events)")
    lines.append(f"plot it        sb3-road plot {result.out} --out {os.path.join(result.out, 'curves.png')}")
    return "\n".join(lines)
