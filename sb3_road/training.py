"""
One offline-to-online run, as ``sb3-road train`` does it: build the model (:func:`sb3_road.config.build_model`),
pre-train offline, fine-tune online with the mixing strategy, evaluate the normalized score every ``eval_every``
environment steps, and write the run folder.

The run folder (see ``docs/cli.md``)::

    config.yml            the fully resolved configuration (env, algo, dataset, mixing, seed, hyper-parameters)
    progress.csv          SB3's CSV logger: time/total_timesteps, eval/normalized_score, road/mixing_ratio, train/...
    mixing_history.csv    step,m,reward: one row per choice of the mixing strategy
    mixing_state.json     the strategy's whole state (for --resume)
    balanced_replay.pt    with --mixing balanced-replay: the density-ratio network and its optimizer (for --resume)
    model.zip             the final model; checkpoints/ holds the intermediate ones (checkpoint_every)
    events.out.tfevents.* TensorBoard logs
    summary.yml           the numbers of the final summary

Everything is written into a hidden sibling folder first and renamed into place at the end, so ``--out`` never
holds a half-written run: a failed or interrupted run leaves ``--out`` as it was.
"""

import csv
import inspect
import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback

from sb3_road.config import OFFLINE_ALGORITHMS, BuildInfo, build_model

RUN_FILES = ("config.yml", "progress.csv", "model.zip")
#: Balanced Replay's density-ratio network and its optimizer (for --resume)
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
    :param mixing_history: ``(step, m, reward)`` of each choice of the mixing strategy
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


def is_run_dir(path: str) -> bool:
    """:return: whether ``path`` holds a finished run (``config.yml``, ``progress.csv``, ``model.zip``)"""
    return all(os.path.isfile(os.path.join(path, name)) for name in RUN_FILES)


# ---------------------------------------------------------------------------------------------- evaluation
class Evaluator:
    """
    Evaluate a policy and turn the returns into the paper's normalized score (Appendix C.1): success rate for the
    goal-reaching tasks, fraction of sub-tasks for kitchen, ``(R - ref_min) / (ref_max - ref_min)`` otherwise.

    :param info: what ``build_model`` returned (environment factory, dataset, env id)
    :param n_episodes: episodes per evaluation
    :param seed: seed of the evaluation environment
    """

    def __init__(self, info: BuildInfo, n_episodes: int, seed: int) -> None:
        from stable_baselines3.common.monitor import Monitor

        self.env_id = info.config["env"]
        self.dataset = info.dataset
        self.n_episodes = n_episodes
        self.env = Monitor(info.make_env())
        self.env.reset(seed=seed + 10_000)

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

    def __call__(self, model: Any) -> tuple[float, float, float | None]:
        """:return: ``(normalized score, mean return, success rate or None)``"""
        from stable_baselines3.common.evaluation import evaluate_policy

        successes: list[bool | None] = []

        def record(local_vars: dict[str, Any], _globals: dict[str, Any]) -> None:
            if local_vars["done"]:
                info = local_vars["info"]
                successes.append(info.get("is_success", info.get("success")))

        returns, _ = evaluate_policy(
            model, self.env, n_eval_episodes=self.n_episodes, deterministic=True, return_episode_rewards=True, callback=record
        )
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
    """

    def __init__(
        self, evaluator: Evaluator, eval_every: int, total_timesteps: int, result: RunResult, progress_bar: bool = True
    ) -> None:
        super().__init__(verbose=0)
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
        return score

    def _mixing_ratio(self) -> float | None:
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is None or getattr(buffer, "mode", "mixed") != "mixed":
            return None
        return float(buffer.offline_fraction)

    def _update_postfix(self) -> None:
        if self.bar is None:
            return
        postfix = {}
        ratio = self._mixing_ratio()
        if ratio is not None:
            postfix["m"] = f"{ratio:.2f}"
        if self.result.evaluations:
            postfix["score"] = f"{self.result.evaluations[-1][1]:.3f}"
        self.bar.set_postfix(postfix, refresh=False)

    def _on_training_start(self) -> None:
        self._start = int(self.model.num_timesteps)
        if self.progress_bar:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, desc="online fine-tuning", unit="step", dynamic_ncols=True, mininterval=0.5)

    def _on_step(self) -> bool:
        step = int(self.model.num_timesteps)
        if self.bar is not None:
            self.bar.update(step - self._start - self.bar.n)
            if step % 100 == 0:
                self._update_postfix()
        if self.eval_every > 0 and step % self.eval_every == 0 and step != self._last_eval_step:
            self.evaluate()
        # with train_freq=(1, "episode") SB3 would finish the episode past the budget: stop at it exactly
        return step - self._start < self.total

    def _on_training_end(self) -> None:
        if self._last_eval_step != int(self.model.num_timesteps):
            self.evaluate()
        if self.bar is not None:
            self.bar.refresh()
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------------------------------- the run folder
def _write_yaml(path: str, content: dict[str, Any]) -> None:
    with open(path, "w") as file:
        yaml.safe_dump(content, file, sort_keys=True)


def _write_history(path: str, history: list[tuple[int, float, float]]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", "m", "reward"])
        writer.writerows([int(step), float(m), float(reward)] for step, m, reward in history)


def _merge_progress(old_path: str, new_path: str) -> None:
    """Append the rows of a resumed run's progress.csv to the earlier ones (the column sets may differ)."""
    tables = []
    for path in (old_path, new_path):
        if os.path.isfile(path) and os.path.getsize(path) > 0:
            with open(path, newline="") as file:
                reader = csv.DictReader(file)
                tables.append((reader.fieldnames or [], list(reader)))
    names: list[str] = []
    for fieldnames, _ in tables:
        names += [name for name in fieldnames if name not in names]
    with open(new_path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=names)
        writer.writeheader()
        for _, rows in tables:
            writer.writerows(rows)


def _read_evaluations(path: str) -> list[tuple[int, float, float]]:
    """The ``(step, normalized score, mean return)`` rows of an earlier progress.csv."""
    evaluations = []
    with open(path, newline="") as file:
        for row in csv.DictReader(file):
            if row.get("eval/mean_reward") not in (None, "") and row.get("time/total_timesteps") not in (None, ""):
                score = row.get("eval/normalized_score")
                evaluations.append(
                    (
                        int(float(row["time/total_timesteps"])),
                        float(score) if score else math.nan,
                        float(row["eval/mean_reward"]),
                    )
                )
    return evaluations


def _staging_dir(out: str) -> str:
    parent, name = os.path.split(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    return os.path.join(parent, f".{name}.tmp-{os.getpid()}-{int(time.time() * 1000)}")


def _publish(staging: str, out: str) -> None:
    """Move the finished run into place: ``out`` holds either the old content or the new run, never a mix."""
    out = os.path.abspath(out)
    if os.path.exists(out):
        old = f"{staging}.old"
        os.rename(out, old)
        os.rename(staging, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(staging, out)


def check_out_dir(out: str) -> None:
    """
    :param out: the run folder to write
    :raises ValueError: when it exists and is not empty
    """
    if os.path.isfile(out) or (os.path.isdir(out) and os.listdir(out)):
        hint = " (it holds a run: continue it with --resume)" if is_run_dir(out) else ""
        raise ValueError(f"--out {out} already exists and is not empty{hint}; choose another folder.")


def check_resume_dir(path: str) -> None:
    """
    :param path: the folder given to ``--resume``
    :raises ValueError: when it is not a finished run folder
    """
    if not os.path.isdir(path):
        raise ValueError(f"--resume {path}: no such folder.")
    if not is_run_dir(path):
        missing = [name for name in RUN_FILES if not os.path.isfile(os.path.join(path, name))]
        raise ValueError(f"--resume {path} is not a run folder: it lacks {', '.join(missing)} (as `sb3-road train` writes).")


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
    progress_bar: bool = True,
    verbose: int = 0,
) -> RunResult:
    """
    Pre-train offline, fine-tune online, evaluate, and write the run folder.

    :param config: a configuration dict or YAML path (flat or rl-zoo3 layout), or None
    :param overrides: keys that replace the configuration's
    :param env_id: the environment id
    :param out: the run folder (must not exist, or be empty); ignored with ``resume``
    :param resume: a run folder to continue: its model, mixing state and progress are loaded, and online
        fine-tuning goes on up to ``online_steps`` (give a larger ``online_steps`` in ``overrides`` to extend it).
        The online part of the replay buffer starts empty again, as it is not saved.
    :param progress_bar: show progress bars
    :param verbose: verbosity of the model
    :return: the :class:`RunResult`
    """
    start_time = time.time()
    if resume is not None:
        check_resume_dir(resume)
        out = resume
        with open(os.path.join(resume, "config.yml")) as file:
            saved = yaml.safe_load(file)
        allowed = {"online_steps", "eval_every", "eval_episodes", "checkpoint_every", "device"}
        changed = sorted(key for key, value in (overrides or {}).items() if key not in allowed and saved.get(key) != value)
        if changed:
            raise ValueError(f"--resume continues the saved run; it cannot change {', '.join(changed)}.")
        config, env_id = saved, None
    else:
        check_out_dir(out)

    staging = _staging_dir(out)
    if resume is not None:
        shutil.copytree(resume, staging)
    else:
        os.makedirs(staging)
    try:
        result = _run_in(staging, config, overrides, env_id, resume is not None, progress_bar, verbose, start_time)
        _publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    result.out = os.path.abspath(out)
    return result


def _run_in(
    staging: str,
    config: Any,
    overrides: dict[str, Any] | None,
    env_id: str | None,
    resuming: bool,
    progress_bar: bool,
    verbose: int,
    start_time: float,
) -> RunResult:
    from stable_baselines3.common.logger import configure

    from sb3_road.common.callbacks import BalancedReplayCallback, MixingCallback

    model, callbacks, info = build_model(config, overrides, env_id, tensorboard_log=None, verbose=verbose)
    resolved = info.config
    mixing_callback = next((callback for callback in callbacks if isinstance(callback, MixingCallback)), None)
    balanced_replay = next((callback for callback in callbacks if isinstance(callback, BalancedReplayCallback)), None)
    if resuming:
        model = model.load(os.path.join(staging, "model.zip"), env=model.get_env(), device=resolved["device"])
        state_path = os.path.join(staging, "mixing_state.json")
        if mixing_callback is not None and os.path.isfile(state_path):
            mixing_callback.load_mixing_state(state_path)
        br_path = os.path.join(staging, BALANCED_REPLAY_STATE)
        if balanced_replay is not None and os.path.isfile(br_path):
            balanced_replay.load_state(br_path)
        os.replace(os.path.join(staging, "progress.csv"), os.path.join(staging, "progress.previous.csv"))
    _write_yaml(os.path.join(staging, "config.yml"), resolved)
    model.set_logger(configure(staging, _log_formats()))

    result = RunResult(out=staging, config=resolved, dataset_size=len(info.dataset))
    if resuming:
        result.evaluations = _read_evaluations(os.path.join(staging, "progress.previous.csv"))
    evaluator = Evaluator(info, resolved["eval_episodes"], resolved["seed"])
    try:
        if resolved["pretrained"] is not None and not resuming:
            done = load_pretrained(model, resolved["pretrained"], resolved)
            if done > resolved["offline_steps"]:
                raise ValueError(
                    f"pretrained={resolved['pretrained']!r} did {done} offline steps, more than offline_steps="
                    f"{resolved['offline_steps']}; set offline_steps={done}."
                )
        done_offline = int(getattr(model, "_n_offline_updates", 0))
        if resolved["algo"] in OFFLINE_ALGORITHMS and done_offline < resolved["offline_steps"]:
            model.pretrain(resolved["offline_steps"] - done_offline, progress_bar=progress_bar)
        online_done = int(model.num_timesteps)
        remaining = resolved["online_steps"] - online_done
        monitor = EvalAndProgressCallback(evaluator, resolved["eval_every"], max(remaining, 0), result, progress_bar)
        monitor.init_callback(model)
        if not resuming:
            monitor.evaluate()  # the score after offline pre-training, at online step 0
        if remaining > 0:
            run_callbacks: list[BaseCallback] = [*callbacks, monitor]
            if resolved["checkpoint_every"] > 0:
                run_callbacks.append(
                    CheckpointCallback(resolved["checkpoint_every"], os.path.join(staging, "checkpoints"), name_prefix="model")
                )
            model.learn(remaining, callback=CallbackList(run_callbacks), reset_num_timesteps=not resuming, log_interval=1)
        elif resuming:
            raise ValueError(
                f"The run already has {online_done} online steps (online_steps={resolved['online_steps']}): "
                "give a larger --online-steps to continue it."
            )
    finally:
        evaluator.close()
    model.save(os.path.join(staging, "model.zip"))
    if mixing_callback is not None:
        result.mixing_history = list(mixing_callback.history)
        mixing_callback.save_mixing_state(os.path.join(staging, "mixing_state.json"))
    if balanced_replay is not None:
        balanced_replay.save_state(os.path.join(staging, BALANCED_REPLAY_STATE))
    _write_history(os.path.join(staging, "mixing_history.csv"), result.mixing_history)
    model.logger.close()
    if resuming:
        _merge_progress(os.path.join(staging, "progress.previous.csv"), os.path.join(staging, "progress.csv"))
        os.remove(os.path.join(staging, "progress.previous.csv"))
    result.wall_time = time.time() - start_time
    _write_yaml(
        os.path.join(staging, "summary.yml"),
        {
            "final_normalized_score": _number(result.final_score),
            "best_normalized_score": _number(result.best_score),
            "online_steps": int(model.num_timesteps),
            "offline_steps": int(getattr(model, "_n_offline_updates", 0)),
            "final_mixing_ratio": None if not result.mixing_history else float(result.mixing_history[-1][1]),
            "wall_time_s": round(result.wall_time, 1),
        },
    )
    return result


def _log_formats() -> list[str]:
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        warnings.warn("tensorboard is not installed: the run writes progress.csv only (pip install tensorboard).")
        return ["csv"]
    return ["csv", "tensorboard"]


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
