"""
Offline-to-online with the Python API: Cal-QL pre-trained on a PointMaze dataset, then fine-tuned online while
ROAD chooses the offline fraction m of each batch.

    python examples/offline_to_online.py            # a few minutes on a CPU
    python examples/offline_to_online.py --tiny     # the same pipeline in well under a minute

The dataset is made here with ``sb3-road collect``'s code and written into the local Minari store
(``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``); nothing is downloaded.
"""

import argparse

import gymnasium as gym
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_road.envs  # registers the paper's tasks
from sb3_road import CalQL, MixedReplayBuffer, OfflineDataset, ROADCallback
from sb3_road.datasets.cli import collect
from sb3_road.datasets.writer import dataset_exists
from sb3_road.envs.scores import normalized_score

SIZES = {  # dataset transitions, offline gradient steps, online env steps, network width, evaluation episodes
    "tiny": dict(dataset_steps=2_000, offline_steps=200, online_steps=900, width=32, eval_episodes=2),
    "default": dict(dataset_steps=20_000, offline_steps=2_000, online_steps=5_000, width=64, eval_episodes=10),
}


def evaluate(model: CalQL, env_id: str, episodes: int) -> float:
    """:return: the normalized score (here the success rate) of the deterministic policy"""
    env = Monitor(gym.make(env_id))
    returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, return_episode_rewards=True)
    return normalized_score(env_id, returns)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tiny", action="store_true", help="a run of well under a minute (the pipeline, not a result)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    size = SIZES["tiny" if args.tiny else "default"]
    th.set_num_threads(1)  # the fastest setting on a few CPU cores

    env_id = sb3_road.envs.maze_env_id("point", "umaze")  # sb3_road/PointMaze-UMaze-Eval-v0
    dataset_id = f"sb3_road/pointmaze-umaze-diverse-example{size['dataset_steps']}-v0"
    if not dataset_exists(dataset_id):
        collect("pointmaze-umaze-diverse", steps=size["dataset_steps"], seed=0, dataset_id=dataset_id, progress_bar=False)
    dataset = OfflineDataset.from_minari(dataset_id)  # Dict observations flattened as the environment's
    print(dataset)

    width = size["width"]
    model = CalQL(
        "MlpPolicy",
        gym.make(env_id),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=dataset, offline_fraction=0.5),
        batch_size=64,
        cql_n_actions=4,
        policy_kwargs=dict(net_arch=dict(pi=[width, width], qf=[width, width])),
        seed=args.seed,
    )
    model.pretrain(size["offline_steps"])  # offline: batches of the dataset alone
    print(
        f"after {size['offline_steps']} offline steps: normalized score {evaluate(model, env_id, size['eval_episodes']):.2f}"
    )

    road = ROADCallback(seed=args.seed)  # UCB over m in {0.1, ..., 0.5}, c = 1; one update per finished episode
    model.learn(size["online_steps"], callback=road)  # online: ROAD writes m into the buffer before each update
    print(f"after {size['online_steps']} online steps: normalized score {evaluate(model, env_id, size['eval_episodes']):.2f}")
    for step, m, reward in road.history:
        print(f"  interval ending at step {step}: m = {m} was in play, reward {reward:g}")


if __name__ == "__main__":
    main()
