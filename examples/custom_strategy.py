"""
A mixing strategy of your own: epsilon-greedy over a few offline fractions, driving Cal-QL's online phase through
``MixingCallback``, exactly where ROAD's UCB would.

    python examples/custom_strategy.py            # a few minutes on a CPU
    python examples/custom_strategy.py --tiny     # well under a minute

A strategy implements ``choose(progress) -> m`` (the same value until the next update) and ``update(reward)``
(the reward observed while the last ``m`` was in play); see docs/own_algorithm.md.
"""

import argparse

import gymnasium as gym
import numpy as np
import torch as th

import sb3_road.envs  # registers the paper's tasks
from sb3_road import CalQL, MixedReplayBuffer, MixingCallback, OfflineDataset
from sb3_road.datasets.cli import collect
from sb3_road.datasets.writer import dataset_exists
from sb3_road.mixing import MixingStrategy


class EpsilonGreedy(MixingStrategy):
    """
    The arm with the best mean reward, or with probability ``epsilon`` a random one.

    :param arms: the candidate offline fractions
    :param epsilon: the probability of a random arm
    :param seed: seed of the random generator
    """

    name = "epsilon-greedy"

    def __init__(self, arms: tuple[float, ...] = (0.1, 0.3, 0.5), epsilon: float = 0.2, seed: int | None = None) -> None:
        super().__init__()
        self._arms, self.epsilon, self.rng = tuple(arms), epsilon, np.random.default_rng(seed)
        self.counts, self.values = np.zeros(len(arms), dtype=int), np.zeros(len(arms))
        self.current: int | None = None  # the arm in play; None until the next choice

    def choose(self, progress=None) -> float:
        if self.current is None:  # a new arm only after an update: choose() may be called again at no cost
            explore = self.rng.random() < self.epsilon or not self.counts.any()
            self.current = int(self.rng.integers(len(self._arms))) if explore else int(np.argmax(self.values))
        self._last_choice = self._arms[self.current]
        return self._last_choice

    def update(self, reward: float) -> None:
        super().update(reward)  # checks the reward and appends [m, reward] to self.history
        self.counts[self.current] += 1
        self.values[self.current] += (reward - self.values[self.current]) / self.counts[self.current]
        self.current = None

    @property
    def arms(self) -> tuple[float, ...]:
        return self._arms

    def arm_values(self) -> list[float]:
        return self.values.tolist()  # logged as road/value/<arm>

    def arm_counts(self) -> list[int]:
        return self.counts.tolist()  # logged as road/count/<arm>


SIZES = {
    "tiny": dict(dataset_steps=2_000, offline_steps=100, online_steps=900, width=32),
    "default": dict(dataset_steps=20_000, offline_steps=2_000, online_steps=5_000, width=64),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tiny", action="store_true", help="a run of well under a minute (the pipeline, not a result)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    size = SIZES["tiny" if args.tiny else "default"]
    th.set_num_threads(1)

    env_id = sb3_road.envs.maze_env_id("point", "umaze")
    dataset_id = f"sb3_road/pointmaze-umaze-diverse-example{size['dataset_steps']}-v0"
    if not dataset_exists(dataset_id):
        collect("pointmaze-umaze-diverse", steps=size["dataset_steps"], seed=0, dataset_id=dataset_id, progress_bar=False)

    width = size["width"]
    model = CalQL(
        "MlpPolicy",
        gym.make(env_id),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=OfflineDataset.from_minari(dataset_id)),
        batch_size=64,
        cql_n_actions=4,
        policy_kwargs=dict(net_arch=dict(pi=[width, width], qf=[width, width])),
        offline_steps=size["offline_steps"],  # learn() pre-trains first
        seed=args.seed,
    )
    strategy = EpsilonGreedy(seed=args.seed)
    # one update every 300 environment steps, rewarded with the mean return of the episodes that ended in it
    model.learn(size["online_steps"], callback=MixingCallback(strategy, update_every_steps=300, reward="return"))
    print("history [m, reward]:", strategy.history)
    print("arm values:", dict(zip(strategy.arms, strategy.arm_values())), "counts:", strategy.arm_counts())
    print("offline fraction now:", model.replay_buffer.offline_fraction)


if __name__ == "__main__":
    main()
