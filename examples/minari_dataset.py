"""
Load a real Minari dataset into sb3_road: read it from the local store (or download it with ``--download``), look at
what ``OfflineDataset`` made of it (flattened Dict observations, episodes, reference scores, Monte-Carlo returns),
check it against its evaluation environment, and pre-train Cal-QL on it for a few steps.

    python examples/minari_dataset.py --dataset D4RL/pointmaze/umaze-v2 --env sb3_road/PointMaze-UMaze-Eval-v0
    python examples/minari_dataset.py --dataset D4RL/pointmaze/umaze-v2 --download   # fetch it first (network)
    python examples/minari_dataset.py --tiny

``--tiny`` (and a run without ``--dataset``) needs no network: it writes a small dataset with the layout of
Minari's D4RL PointMaze datasets (Dict observations, truncated episodes, reference scores in the metadata) with
sb3_road's own writer (``sb3-road collect``) into a temporary Minari store, and reads that one.
"""

import argparse
import atexit
import os
import shutil
import tempfile

import gymnasium as gym
import numpy as np
import torch as th


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default=None, help="a Minari id (default: a stand-in written here)")
    parser.add_argument("--env", default="sb3_road/PointMaze-UMaze-Eval-v0", help="the evaluation environment")
    parser.add_argument("--download", action="store_true", help="download the dataset if the local store lacks it")
    parser.add_argument("--tiny", action="store_true", help="a stand-in dataset and a few gradient steps")
    args = parser.parse_args()
    th.set_num_threads(1)
    if args.dataset is None or args.tiny:
        # a temporary store, set before Minari is imported, so that the user's store is left alone
        os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="minari-")
        atexit.register(shutil.rmtree, os.environ["MINARI_DATASETS_PATH"], ignore_errors=True)
        from sb3_road.datasets.cli import collect

        args.dataset = "sb3_road/pointmaze-umaze-diverse-standin-v0"
        collect("pointmaze-umaze-diverse", steps=1_500 if args.tiny else 20_000, dataset_id=args.dataset, progress_bar=False)
        print(f"wrote {args.dataset} into {os.environ['MINARI_DATASETS_PATH']} (removed at exit)")

    import minari

    import sb3_road.envs  # noqa: F401  (registers the evaluation environments)
    from sb3_road import CalQL, MixedReplayBuffer, OfflineDataset
    from sb3_road.common.returns import episode_returns_to_go

    dataset = OfflineDataset.from_minari(args.dataset, download=args.download)
    raw = minari.load_dataset(args.dataset)  # Minari's own view of the same files
    print(dataset)
    print("Minari observation space:", raw.observation_space)
    print(f"flattened to {dataset.observations.shape[1]} entries (gymnasium.spaces.flatten, the Dict's keys in order)")
    lengths = np.diff(np.concatenate([[0], dataset.episode_ends]))
    print(
        f"episodes: {dataset.num_episodes} (lengths {lengths.min()} to {lengths.max()}), terminals {dataset.terminals.sum()}"
    )
    print(f"reference scores: min {dataset.ref_min_score}, max {dataset.ref_max_score}")
    returns = episode_returns_to_go(dataset.rewards, dataset.episode_ends, dataset.terminals, gamma=0.99)
    print(f"Monte-Carlo returns (gamma 0.99): mean {returns.mean():.3f}, max {returns.max():.3f}")

    env = gym.make(args.env)
    dataset.check_spaces(env.observation_space, env.action_space)  # a clear ValueError if they do not fit
    model = CalQL(
        "MlpPolicy",
        env,
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=dataset),
        batch_size=64,
        cql_n_actions=4,
        policy_kwargs=dict(net_arch=dict(pi=[32, 32], qf=[32, 32])),
    )
    steps = 50 if args.tiny else 1_000
    model.pretrain(steps, log_interval=steps)
    print(f"{steps} offline gradient steps of Cal-QL on {args.dataset}: done")


if __name__ == "__main__":
    main()
