"""
ROAD with an algorithm that has no offline phase: sb3-contrib's TQC, fine-tuned online on a mixed buffer (a fixed
offline dataset replayed next to its own experience), with ROAD choosing the offline fraction of each batch.

    python examples/road_with_tqc.py            # a few minutes on a CPU
    python examples/road_with_tqc.py --tiny     # well under a minute

The same works for SB3's SAC and TD3 and sb3-contrib's CrossQ: only the buffer and the callback are sb3_road's.
The command line does it too: ``sb3-road train --algo tqc --env ID --dataset ID``.
"""

import argparse

import gymnasium as gym
import torch as th
from sb3_contrib import TQC

import sb3_road.envs  # registers the paper's tasks
from sb3_road import MixedReplayBuffer, OfflineDataset, ROADCallback
from sb3_road.datasets.cli import collect
from sb3_road.datasets.writer import dataset_exists

SIZES = {
    "tiny": dict(dataset_steps=2_000, online_steps=900, width=32),
    "default": dict(dataset_steps=20_000, online_steps=10_000, width=256),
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

    model = TQC(
        "MlpPolicy",
        gym.make(env_id),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=OfflineDataset.from_minari(dataset_id), offline_fraction=0.5),
        learning_starts=0,  # the offline data is there from the first step: no random warm-up
        batch_size=64,
        top_quantiles_to_drop_per_net=2,
        policy_kwargs=dict(net_arch=[size["width"], size["width"]], n_critics=2),
        seed=args.seed,
    )
    road = ROADCallback(seed=args.seed)
    model.learn(size["online_steps"], callback=road)
    for step, m, reward in road.history:
        print(f"  interval ending at step {step}: m = {m} was in play, reward {reward:g}")
    print("UCB values per arm:", dict(zip(road.strategy.arms, road.strategy.arm_values())))


if __name__ == "__main__":
    main()
