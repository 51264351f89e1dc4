"""
Balanced Replay's extra cost per gradient step, against the plain mixed buffer, in one process.

Two CQL models with the same networks (paper Table 1: policy 256-256, Q 256-256-256-256, batch 256) train on the
same offline data of HalfCheetah's shape (17-dim observations, 6-dim actions, random values: the cost does not
depend on them) and the same online data:

- **mixed**: ``MixedReplayBuffer`` with ``offline_fraction=0.5``; one step is ``model.train(1, 256)``;
- **balanced replay**: ``BalancedReplayBuffer``; one step is ``model.train(1, 256)``, whose draw first runs what
  ``BalancedReplayCallback`` hooks into the buffer (256 offline and 256 online uniform samples, the density-ratio
  network's update, MLP 256-256, and the previous batch's priorities written into the tree) and then draws through
  the sum-tree.

The variants are timed in interleaved blocks of ``--steps`` steps, ``--repeats`` times, and the median of the
per-step times is reported, with the parts of Balanced Replay's step (the prioritized draw and the callback's
update) timed separately in the same blocks. On a shared CPU the difference of two whole steps is noisier than the
extra cost itself; the sum of the parts (callback + sum-tree draw - mixed draw) measures it directly. The cost of
adding one transition (once per env step) is timed for both buffers too.

Usage: ``python benchmarks/balanced_replay_cost.py [--offline 1000000] [--online 100000] [--steps 10] [--repeats 5]``
"""

import argparse
import json
import os
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure

from sb3_road import CQL, OfflineDataset
from sb3_road.common.balanced_replay import BalancedReplayBuffer
from sb3_road.common.buffers import MixedReplayBuffer
from sb3_road.common.callbacks import BalancedReplayCallback

OBS_DIM, ACT_DIM = 17, 6


class ShapeEnv(gym.Env):
    """HalfCheetah's spaces; never stepped here."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}


def random_dataset(n: int, rng: np.random.Generator) -> OfflineDataset:
    return OfflineDataset.from_arrays(
        observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        actions=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        rewards=rng.standard_normal(n).astype(np.float32),
        terminals=np.zeros(n, dtype=bool),
        timeouts=(np.arange(n) % 1000) == 999,
        next_observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
    )


def make_model(buffer_class: type, dataset: OfflineDataset, online: int, rng: np.random.Generator) -> CQL:
    kwargs = dict(dataset=dataset) if buffer_class is BalancedReplayBuffer else dict(dataset=dataset, offline_fraction=0.5)
    model = CQL(
        "MlpPolicy",
        ShapeEnv(),
        replay_buffer_class=buffer_class,
        replay_buffer_kwargs=kwargs,
        buffer_size=online,
        batch_size=256,
        seed=0,
        precision="fp32",
    )
    model.set_logger(configure(None, []))
    observations = rng.standard_normal((online, 1, OBS_DIM), dtype=np.float32)
    actions = rng.uniform(-1, 1, (online, 1, ACT_DIM)).astype(np.float32)
    for i in range(online):  # through add(), so that the tree gets each online transition's priority
        model.replay_buffer.add(observations[i], observations[i], actions[i], np.zeros(1), np.zeros(1), [{}])
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--offline", type=int, default=1_000_000, help="offline transitions (HalfCheetah D4RL: 1M)")
    parser.add_argument("--online", type=int, default=100_000, help="online transitions stored")
    parser.add_argument("--steps", type=int, default=10, help="gradient steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="blocks of each variant, interleaved")
    parser.add_argument("--json", default=None, help="write the raw results here")
    args = parser.parse_args()
    th.set_num_threads(1)
    rng = np.random.default_rng(0)
    dataset = random_dataset(args.offline, rng)
    mixed = make_model(MixedReplayBuffer, dataset, args.online, rng)
    balanced = make_model(BalancedReplayBuffer, dataset, args.online, rng)
    callback = BalancedReplayCallback()
    callback.init_callback(balanced)
    buffer = balanced.replay_buffer
    hook_time = [0.0]

    def timed_update() -> None:  # the hook the callback puts into the buffer, timed
        before = time.perf_counter()
        callback._update()
        hook_time[0] += time.perf_counter() - before

    buffer.before_sample = timed_update

    def time_mixed() -> float:
        start = time.perf_counter()
        for _ in range(args.steps):
            mixed.train(1, 256)
        return (time.perf_counter() - start) / args.steps

    def time_balanced() -> tuple[float, float]:
        hook_time[0] = 0.0
        start = time.perf_counter()
        for _ in range(args.steps):
            balanced.train(1, 256)  # rescores the previous batch and trains w (the hook), then draws and trains
        return (time.perf_counter() - start) / args.steps, hook_time[0] / args.steps

    def time_draws() -> tuple[float, float]:
        start = time.perf_counter()
        for _ in range(args.steps):
            mixed.replay_buffer.sample(256)
        plain = time.perf_counter() - start
        buffer.before_sample = None
        start = time.perf_counter()
        for _ in range(args.steps):
            buffer.sample(256)
        prioritized = time.perf_counter() - start
        buffer.pop_sampled()
        buffer.before_sample = timed_update
        return plain / args.steps, prioritized / args.steps

    one_obs = np.zeros((1, OBS_DIM), np.float32)
    one_action = np.zeros((1, ACT_DIM), np.float32)

    def time_adds() -> tuple[float, float]:
        times = []
        for model in (mixed, balanced):  # the buffers are full: each add overwrites the oldest slot, as in a long run
            start = time.perf_counter()
            for _ in range(20 * args.steps):
                model.replay_buffer.add(one_obs, one_obs, one_action, np.zeros(1), np.zeros(1), [{}])
            times.append((time.perf_counter() - start) / (20 * args.steps))
        return times[0], times[1]

    time_mixed(), time_balanced()  # warm-up
    keys = ("mixed", "balanced", "callback", "draw_mixed", "draw_balanced", "add_mixed", "add_balanced")
    results: dict[str, list[float]] = {key: [] for key in keys}
    for _ in range(args.repeats):
        results["mixed"].append(time_mixed())
        step, in_callback = time_balanced()
        results["balanced"].append(step)
        results["callback"].append(in_callback)
        draw_mixed, draw_balanced = time_draws()
        results["draw_mixed"].append(draw_mixed)
        results["draw_balanced"].append(draw_balanced)
        add_mixed, add_balanced = time_adds()
        results["add_mixed"].append(add_mixed)
        results["add_balanced"].append(add_balanced)
    median = {key: statistics.median(values) for key, values in results.items()}
    extra = median["balanced"] - median["mixed"]
    print(f"offline {args.offline}, online {args.online}, {args.repeats} x {args.steps} steps, batch 256, 1 thread")
    print(f"mixed buffer step            {median['mixed'] * 1e3:8.2f} ms")
    share = extra / median["mixed"]
    print(f"balanced replay step         {median['balanced'] * 1e3:8.2f} ms  ({extra * 1e3:+.2f} ms, {share:+.1%})")
    print(f"  of which the callback      {median['callback'] * 1e3:8.2f} ms  (density-ratio update + priorities)")
    print(f"draw of 256, mixed           {median['draw_mixed'] * 1e3:8.2f} ms")
    print(f"draw of 256, sum-tree        {median['draw_balanced'] * 1e3:8.2f} ms")
    print(f"add of one transition, mixed {median['add_mixed'] * 1e6:8.1f} us")
    print(f"add of one transition, BR    {median['add_balanced'] * 1e6:8.1f} us  (per env step, not per gradient step)")
    parts = median["callback"] + median["draw_balanced"] - median["draw_mixed"]
    print(f"extra from the parts         {parts * 1e3:8.2f} ms  (callback + sum-tree draw - mixed draw)")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as file:
            json.dump(
                dict(
                    args=vars(args),
                    per_step_s=results,
                    median_s=median,
                    python=platform.python_version(),
                    torch=th.__version__,
                    processor=platform.processor() or platform.machine(),
                    load_average=os.getloadavg(),
                ),
                file,
                indent=1,
            )


if __name__ == "__main__":
    main()
