"""
rl-zoo3 as a client of sb3_road: ``python -m sb3_road.zoo train --algo calql --env ENV -conf zoo_configs/calql.yml
--gym-packages sb3_road.envs ...`` runs rl-zoo3's own ``train()`` and ``ExperimentManager`` (its evaluation, saving
and logging), with sb3_road's algorithms registered.

What this module does before handing over to rl-zoo3:

- it registers ``calql`` and ``cql`` in ``rl_zoo3.ALGOS`` and in the references that ``rl_zoo3.train`` and
  ``rl_zoo3.exp_manager`` hold (the same dict, but each is checked);
- it makes ``MixedReplayBuffer`` resolvable where rl-zoo3 ``eval``s ``replay_buffer_class`` (``rl_zoo3.exp_manager``);
- it refuses ``--sampler auto``: rl-zoo3 loads that sampler from OptunaHub, which is a download;
- it gives rl-zoo3 the run files that ``sb3-road train`` writes, so that ``sb3-road plot`` reads zoo runs too: its
  evaluation also logs ``eval/normalized_score`` (:class:`ScoredEvalCallback`), and its log folder
  (``logs/<algo>/<env>_<n>/``) gets ``progress.csv`` (SB3's CSV logger), ``mixing_history.csv`` and a
  ``config.yml`` that names the run for the plots (:func:`experiment_manager_class`). rl-zoo3's own files
  (``<env>/config.yml``, ``evaluations.npz``, ``best_model.zip``, ...) are unchanged.

The offline pre-training runs inside ``learn()`` (``offline_steps`` in the YAML), so rl-zoo3's
``model.learn(n_timesteps)`` pre-trains and then fine-tunes. The mixing strategy is the callback
:class:`MixingSpecCallback`, given in the YAML as rl-zoo3 gives any callback.
"""

import csv
import functools
import os
import sys
from collections.abc import Sequence
from typing import Any

import yaml
from stable_baselines3.common.callbacks import EvalCallback

from sb3_road.common.callbacks import MixingCallback

#: What ``register()`` adds to rl-zoo3's algorithms.
ZOO_ALGORITHMS = ("calql", "cql")


class MixingSpecCallback(MixingCallback):
    """
    A :class:`~sb3_road.common.callbacks.MixingCallback` built from a mixing spec, so that a YAML file can name it::

        callback:
          - sb3_road.zoo.MixingSpecCallback:
              spec: road:c=0.5
              update_every_episodes: 1

    :param spec: a mixing spec of :func:`sb3_road.mixing.parse_mixing_spec` (not ``buffer``: that is a buffer mode,
        ``replay_buffer_kwargs: "dict(..., mode='buffer')"``, with no callback)
    :param seed: seed of the strategy's random generator (None: the model's seed)
    :param kwargs: the other arguments of ``MixingCallback`` (``update_every_episodes``, ``update_every_steps``,
        ``reward``, ``verbose``)
    """

    def __init__(self, spec: str = "road", seed: int | None = None, **kwargs: Any) -> None:
        from sb3_road.mixing import parse_mixing_spec

        strategy, mode = parse_mixing_spec(spec, seed=seed)
        if mode == "balanced-replay":
            raise ValueError(
                "balanced-replay is a buffer (BalancedReplayBuffer) with its own callback (BalancedReplayCallback), not "
                "a mixing strategy: run it with `sb3-road train --mixing balanced-replay`."
            )
        if strategy is None:
            raise ValueError(
                f"The mixing spec {spec!r} is the Buffer baseline, a buffer mode: drop the callback and put "
                "mode='buffer' into replay_buffer_kwargs."
            )
        self.spec = spec
        self._seed_given = seed is not None
        super().__init__(strategy, **kwargs)

    def _init_callback(self) -> None:
        if not self._seed_given and getattr(self.model, "seed", None) is not None:
            from sb3_road.mixing import parse_mixing_spec

            self.strategy, _ = parse_mixing_spec(self.spec, seed=int(self.model.seed))
        super()._init_callback()


class ScoredEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback``, which rl-zoo3 runs every ``--eval-freq`` steps, that also logs the paper's normalized
    score (``eval/normalized_score``, Appendix C.1: :func:`sb3_road.envs.scores.normalized_score`) in the same row
    as rl-zoo3's ``eval/mean_reward``, as ``sb3-road train`` does. The reference scores of dense tasks come from
    the model's offline dataset. Where no score is defined (a dense task without reference scores), nothing more
    is logged. Every argument is ``EvalCallback``'s.
    """

    def _init_callback(self) -> None:
        super()._init_callback()
        self._returns: list[float] = []
        self._successes: list[Any] = []
        specs = self.eval_env.get_attr("spec")
        self._env_id = getattr(specs[0], "id", None) if specs else None

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self._returns, self._successes = [], []  # an evaluation starts in super()._on_step()
        return super()._on_step()

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        if not locals_["done"]:
            return
        info = locals_["info"]
        # evaluate_policy calls this before it counts the episode: its return is the Monitor's, or the running sum
        episode = info.get("episode")
        self._returns.append(float(episode["r"]) if episode is not None else float(locals_["current_rewards"][locals_["i"]]))
        self._successes.append(info.get("is_success"))
        score = self.normalized_score()
        if score is not None:
            self.logger.record("eval/normalized_score", score)  # the last episode's record holds the whole set

    def normalized_score(self) -> float | None:
        """:return: the normalized score of the episodes of the evaluation so far, or None where it is undefined"""
        from sb3_road.envs.scores import normalized_score

        if self._env_id is None or not self._returns:
            return None
        dataset = getattr(getattr(self.model, "replay_buffer", None), "dataset", None)
        flags = None if any(flag is None for flag in self._successes) else [bool(flag) for flag in self._successes]
        try:
            return float(
                normalized_score(
                    self._env_id,
                    self._returns,
                    flags,
                    getattr(dataset, "ref_min_score", None),
                    getattr(dataset, "ref_max_score", None),
                )
            )
        except ValueError:
            return None


def _write_mixing_history(path: str, history: Sequence[tuple[int, float, float]]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", "m", "reward"])
        writer.writerows([int(step), float(m), float(reward)] for step, m, reward in history)


@functools.cache
def experiment_manager_class() -> type:
    """
    rl-zoo3's ``ExperimentManager`` with the run files of ``sb3-road train`` added to its log folder:

    - ``progress.csv``: SB3's CSV logger, added to the model's logger before ``learn()`` (offline pre-training
      rows included), next to rl-zoo3's stdout and TensorBoard outputs;
    - ``mixing_history.csv``: ``step,m,reward``, one row per update of the mixing strategy
      (:class:`MixingSpecCallback`), written when rl-zoo3 saves the model;
    - ``config.yml``: what ``sb3-road plot`` groups runs by (``env``, ``algo``, ``mixing``, ``seed``, ``dataset``,
      the steps); the hyper-parameters stay in rl-zoo3's own ``<env>/config.yml``, which ``zoo_config`` names.
      It is a description for the plots, not a configuration that ``sb3-road train`` runs (its ``runner`` key
      is refused there).

    :return: the subclass (made once; importing rl-zoo3 is left until it is needed)
    """
    from rl_zoo3.exp_manager import ExperimentManager
    from stable_baselines3.common.logger import make_output_format
    from stable_baselines3.common.utils import configure_logger

    class RunFilesExperimentManager(ExperimentManager):
        def learn(self, model: Any) -> None:
            if not model._custom_logger:
                # the logger that pre-training or SB3's learn() would make, made here so that the CSV joins it
                model.set_logger(configure_logger(model.verbose, model.tensorboard_log, type(model).__name__, True))
            model.logger.output_formats.append(make_output_format("csv", self.save_path))
            super().learn(model)

        def save_trained_model(self, model: Any) -> None:
            super().save_trained_model(model)
            mixing = [callback for callback in self.callbacks if isinstance(callback, MixingCallback)]
            buffer = getattr(model, "replay_buffer", None)
            if getattr(buffer, "mode", None) == "buffer":
                spec = "buffer"
            elif mixing:
                spec = getattr(mixing[0], "spec", type(mixing[0].strategy).__name__)
            else:  # no strategy: the buffer's offline_fraction stays as it is
                fraction = getattr(buffer, "offline_fraction", None)
                spec = None if fraction is None else f"fixed:{fraction:g}"
            _write_mixing_history(os.path.join(self.save_path, "mixing_history.csv"), mixing[0].history if mixing else [])
            dataset = getattr(buffer, "dataset", None)
            description = {
                "runner": "rl_zoo3",
                "env": self.env_name.gym_id,
                "algo": self.algo,
                "mixing": spec,
                "label": None,
                "seed": int(self.seed),
                "dataset": getattr(dataset, "source", None),
                "offline_steps": int(getattr(model, "_n_offline_updates", 0)),
                "online_steps": int(model.num_timesteps),
                "eval_episodes": int(self.n_eval_episodes),
                "zoo_config": os.path.join(str(self.env_name), "config.yml"),
            }
            with open(os.path.join(self.save_path, "config.yml"), "w") as file:
                yaml.safe_dump(description, file, sort_keys=True)

    return RunFilesExperimentManager


def register() -> None:
    """
    Register sb3_road with rl-zoo3 (idempotent): ``calql`` and ``cql`` in its algorithms, ``MixedReplayBuffer``
    and :class:`MixingSpecCallback` where it evaluates names from the YAML, :class:`ScoredEvalCallback` as its
    evaluation callback and :func:`experiment_manager_class` as the ``ExperimentManager`` of ``rl_zoo3.train``.
    """
    import rl_zoo3
    import rl_zoo3.exp_manager
    import rl_zoo3.train
    import rl_zoo3.utils

    from sb3_road import CQL, CalQL, MixedReplayBuffer

    algorithms = {"calql": CalQL, "cql": CQL}
    for module in (rl_zoo3, rl_zoo3.utils, rl_zoo3.train, rl_zoo3.exp_manager):
        module.ALGOS.update(algorithms)
    # rl-zoo3 evaluates `replay_buffer_class: MixedReplayBuffer` in the namespace of rl_zoo3.exp_manager
    rl_zoo3.exp_manager.MixedReplayBuffer = MixedReplayBuffer  # type: ignore[attr-defined]
    rl_zoo3.exp_manager.MixingSpecCallback = MixingSpecCallback  # type: ignore[attr-defined]
    # the names rl-zoo3 builds its evaluation and its experiment from: sb3_road's subclasses, with the run files
    rl_zoo3.exp_manager.EvalCallback = ScoredEvalCallback  # type: ignore[attr-defined]
    rl_zoo3.train.ExperimentManager = experiment_manager_class()  # type: ignore[attr-defined]


def _check_arguments(argv: Sequence[str]) -> None:
    argv = list(argv)
    for index, item in enumerate(argv):
        value = item.split("=", 1)[1] if item.startswith("--sampler=") else None
        if item == "--sampler" and index + 1 < len(argv):
            value = argv[index + 1]
        if value == "auto":
            raise ValueError(
                "--sampler auto loads OptunaHub's AutoSampler, which downloads code; use --sampler tpe or --sampler random."
            )


def train(argv: Sequence[str] | None = None) -> None:
    """
    Run rl-zoo3's ``train()`` with sb3_road registered.

    :param argv: rl-zoo3's training arguments (None: ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    _check_arguments(argv)
    register()
    from rl_zoo3.train import train as zoo_train

    saved = sys.argv
    sys.argv = ["sb3_road.zoo train", *argv]
    try:
        zoo_train()
    finally:
        sys.argv = saved


def main(argv: Sequence[str] | None = None) -> int:
    """
    ``python -m sb3_road.zoo train ...``: rl-zoo3's training script with sb3_road's algorithms.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    :return: exit code
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: python -m sb3_road.zoo train [rl-zoo3 train arguments]\n"
            "  e.g. python -m sb3_road.zoo train --algo calql --env sb3_road/PointMaze-UMaze-Eval-v0 "
            "-conf zoo_configs/calql-cpu.yml --gym-packages sb3_road.envs\n"
            "rl-zoo3's --sampler auto needs a download (OptunaHub) and is refused; use tpe or random."
        )
        return 0 if argv else 2
    if argv[0] != "train":
        print(f"python -m sb3_road.zoo: unknown command {argv[0]!r}; only 'train' is offered.", file=sys.stderr)
        return 2
    try:
        train(argv[1:])
    except ValueError as error:
        print(f"python -m sb3_road.zoo: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
