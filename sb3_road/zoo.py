"""
rl-zoo3 as a client of sb3_road: ``python -m sb3_road.zoo train --algo calql --env ENV -conf zoo_configs/calql.yml
--gym-packages sb3_road.envs ...`` runs rl-zoo3's own ``train()`` and ``ExperimentManager`` (its evaluation, saving
and logging), with sb3_road's algorithms registered.

What this module does before handing over to rl-zoo3:

- it registers ``calql`` and ``cql`` in ``rl_zoo3.ALGOS`` and in the references that ``rl_zoo3.train`` and
  ``rl_zoo3.exp_manager`` hold (the same dict, but each is checked);
- it makes ``MixedReplayBuffer`` resolvable where rl-zoo3 ``eval``s ``replay_buffer_class`` (``rl_zoo3.exp_manager``);
- it refuses ``--sampler auto``: rl-zoo3 loads that sampler from OptunaHub, which is a download.

The offline pre-training runs inside ``learn()`` (``offline_steps`` in the YAML), so rl-zoo3's
``model.learn(n_timesteps)`` pre-trains and then fine-tunes. The mixing strategy is the callback
:class:`MixingSpecCallback`, given in the YAML as rl-zoo3 gives any callback.
"""

import sys
from collections.abc import Sequence
from typing import Any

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


def register() -> None:
    """Register sb3_road's algorithms and ``MixedReplayBuffer`` with rl-zoo3 (idempotent)."""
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
