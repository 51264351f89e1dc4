"""
How the online share of Balanced Replay's priorities evolves from ``init_online_fraction``, with the real buffer and
no networks: every drawn transition is rescored to 1 (as if the density ratio were 1 everywhere), so the only thing
that moves the share is the rule for unscored online transitions. Two loops: one transition then one batch of 256
per step, and 1,000 transitions then 1,000 batches (the Cal-QL authors' episode loop).

Usage: ``python benchmarks/balanced_replay_share.py`` (about half a minute; docs/balanced_replay_pex.md quotes it)
"""

import time

import numpy as np
from gymnasium import spaces

from sb3_road import OfflineDataset
from sb3_road.common.balanced_replay import BalancedReplayBuffer


def main() -> None:
    rng = np.random.default_rng(0)
    n_offline = 1_000_000
    observations = rng.standard_normal((n_offline, 2)).astype(np.float32)
    dataset = OfflineDataset.from_arrays(
        observations=observations,
        actions=np.zeros((n_offline, 2), np.float32),
        rewards=np.zeros(n_offline),
        terminals=np.zeros(n_offline),
        timeouts=np.arange(n_offline) % 1000 == 999,
        next_observations=observations,
    )
    obs_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    zeros = np.zeros((1, 2), np.float32)
    for loop in ("step", "episode"):
        np.random.seed(0)
        buffer = BalancedReplayBuffer(100_000, obs_space, action_space, dataset=dataset, init_online_fraction=0.5)
        start, first_batch = time.time(), None
        for n in range(1, 5001):
            buffer.add(zeros, zeros, zeros, np.zeros(1), np.zeros(1), [{}])
            if loop == "step" or n % 1000 == 0:
                for _ in range(1 if loop == "step" else 1000):
                    batch = buffer.sample(256)
                    if first_batch is None:
                        first_batch = 1.0 - batch.is_offline.float().mean().item()
                    ((leaves, _),) = buffer.pop_sampled()
                    buffer.update_priorities(leaves, np.ones(len(leaves)))
            if n in (1000, 5000):
                print(
                    f"{loop} loop, {n} online steps: online share of the priorities {buffer.online_share_of_priorities():.4f} "
                    f"(uniform {n / (n_offline + n):.4f}); first batch online {first_batch:.3f}; {time.time() - start:.1f} s"
                )


if __name__ == "__main__":
    main()
