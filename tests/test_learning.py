"""
Learning in the default suite (and so in CI): offline Cal-QL on a tiny PointEnv dataset reaches the goal, and online
fine-tuning with a mixed buffer keeps it. Every hyper-parameter is set here, so that changes of the library's
defaults do not move this test. It took 16-24 s on one thread of the project's shared 2-core machine (2026-12-15,
load average about 7 from other jobs). The longer learning runs carry the ``expensive`` marker.

It fails on gross breaks of the update (tests/mutants.py, run with ``--tests=tests/test_learning.py``: the sign of
``1 - done``, the actor loss's sign or its entropy term, a critic that ignores the conservative term); the subtle
ones are the job of the hand computation in tests/test_cql_update.py.
"""

import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_road import CalQL, OfflineDataset
from tests.conftest import PointEnv, dataset_from_columns

#: share of the stochastic policy's episodes that the fine-tuned policy may lose against the pre-trained one
FINE_TUNING_MARGIN = 0.3


def two_goal_dataset(n_episodes: int = 20, seed: int = 0) -> OfflineDataset:
    """
    PointEnv episodes of two behaviours from the same start: half head for the goal (1, 1) and reach it, half head
    for (-1, 1) and time out without reward. Imitating the data averages the two into heading for (0, 1), which
    fails; only values learned from the rewards single out the first behaviour.
    """
    rng = np.random.default_rng(seed)
    env = PointEnv()
    columns: dict[str, list] = {key: [] for key in ("obs", "act", "rew", "next", "term", "trunc")}
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=episode)
        target = np.array([1.0, 1.0] if episode % 2 == 0 else [-1.0, 1.0])
        while True:
            action = np.clip((target - obs) * 3 + 0.3 * rng.standard_normal(2), -1, 1).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(columns, (obs, action, reward, next_obs, terminated, truncated)):
                columns[key].append(value)
            obs = next_obs
            if terminated or truncated:
                break
    return dataset_from_columns(columns, ref_min_score=0.0, ref_max_score=1.0)


def _success(model: CalQL, seed: int) -> tuple[float, float]:
    """Success of the deterministic policy (PointEnv always starts at the origin: one episode says it all) and
    the share of 20 episodes of the stochastic policy that reach the goal."""
    env = PointEnv()
    env.reset(seed=seed)
    th.manual_seed(seed)
    deterministic, _ = evaluate_policy(model, env, n_eval_episodes=1, deterministic=True, warn=False)
    stochastic, _ = evaluate_policy(model, env, n_eval_episodes=20, deterministic=False, warn=False)
    return float(deterministic), float(stochastic)


def test_calql_learns_offline_and_fine_tuning_keeps_it():
    dataset = two_goal_dataset()
    rewarded = dataset.rewards.reshape(-1) > 0
    assert rewarded.sum() == 10 and dataset.terminals[rewarded].all()  # the ten episodes toward (1, 1) reach it
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        model = CalQL(
            "MlpPolicy",
            PointEnv(),
            replay_buffer_kwargs=dict(dataset=dataset, offline_fraction=0.5),
            policy_kwargs=dict(net_arch=[32, 32], log_std_offset=0.0, log_std_bounds=(-20.0, 2.0), orthogonal_init=False),
            buffer_size=10_000,
            batch_size=64,
            gamma=0.9,
            tau=0.005,
            cql_n_actions=4,
            cql_min_q_weight=1.0,
            cql_lagrange=False,
            cql_max_target_backup=False,
            backup_entropy=False,
            ent_coef="auto_0.1",
            actor_learning_rate=1e-3,
            critic_learning_rate=1e-3,
            learning_starts=0,
            train_freq=1,
            gradient_steps=1,
            reward_scale=1.0,
            reward_bias=0.0,
            precision="fp32",
            seed=0,
            device="cpu",
        )
        untrained = _success(model, seed=0)
        model.pretrain(900)
        pretrained = _success(model, seed=0)
        model.learn(300)
        fine_tuned = _success(model, seed=0)
    finally:
        th.set_num_threads(threads)
    print(f"success (deterministic, stochastic): untrained {untrained}, pre-trained {pretrained}, fine-tuned {fine_tuned}")
    assert untrained[0] == 0.0 and untrained[1] <= 0.1, untrained  # the task is not solved by chance
    # offline: the deterministic policy reaches the goal, and so does a good share of the stochastic one
    assert pretrained[0] == 1.0 and pretrained[1] >= 0.7, pretrained
    # online: 300 steps of real episodes (15 or more) in the buffer, and the policy still reaches the goal
    assert model.num_timesteps == 300 and np.isfinite(model.replay_buffer.mc_returns[:280, 0]).all()
    assert fine_tuned[0] == 1.0 and fine_tuned[1] >= pretrained[1] - FINE_TUNING_MARGIN, (pretrained, fine_tuned)
