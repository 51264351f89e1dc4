"""Profile one CQL/Cal-QL gradient step of the paper's configuration (Adroit-door sizes) with torch.profiler.

Usage: ``python benchmarks/profile_step.py [--threads 1] [--precision bf16] [--qf 256,256,256,256] [--steps 10]``
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from torch.profiler import ProfilerActivity, profile

from sb3_road import CalQL, OfflineDataset

OBS_DIM, ACT_DIM = 39, 28


class DoorSizedEnv(gym.Env):
    """An environment with Adroit-door's spaces (obs 39, act 28), for building models; it never learns anything."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}


def synthetic_dataset(n: int, seed: int = 0, episode_length: int = 200) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    timeouts = np.arange(n) % episode_length == episode_length - 1
    return OfflineDataset.from_arrays(
        observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        actions=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        rewards=rng.standard_normal(n).astype(np.float32),
        terminals=np.zeros(n, dtype=bool),
        timeouts=timeouts,
        next_observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=th.get_num_threads())
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--qf", default="256,256,256,256")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rows", type=int, default=30)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    qf = [int(x) for x in args.qf.split(",")]
    model = CalQL(
        "MlpPolicy",
        DoorSizedEnv(),
        replay_buffer_kwargs=dict(dataset=synthetic_dataset(10_000)),
        policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=qf)),
        precision=args.precision,
        cql_lagrange=True,
        device="cpu",
        seed=0,
    )
    model.pretrain(3)
    start = time.perf_counter()
    model.pretrain(args.steps, log_interval=10**9)
    print(f"steps/s {args.steps / (time.perf_counter() - start):.2f}")
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        model.pretrain(args.steps, log_interval=10**9)
    print(
        prof.key_averages(group_by_input_shape=True).table(
            sort_by="self_cpu_time_total", row_limit=args.rows, max_name_column_width=40, max_shapes_column_width=70
        )
    )


if __name__ == "__main__":
    main()
