"""
Overhead of the mixing callback per environment step, as a fraction of the online loop's time.

Two measures, each the median over ``--repeats`` runs of SAC on Pendulum-v1 with a MixedReplayBuffer:

1. hooks: the time spent inside the callback's hooks (``on_training_start``, ``on_step``, ``on_rollout_*``,
   and the strategy updates they trigger), timed with ``perf_counter_ns`` around each call, divided by the
   wall time of ``learn()`` of the same run. Without a callback SB3 still calls the same hooks on a
   ``ConvertCallback(None)``; the baseline run passes that callback explicitly and times it the same way,
   and "net" is the difference, the cost that adding the callback brings. Gross includes the timer's own cost
   and SB3's base-class hook calls, so it overstates.
2. A/B: ``learn()`` with ``ROADCallback`` against ``learn()`` without a callback, same seeds. It includes
   everything but is at the mercy of timing noise, which on a shared machine is larger than the effect.

Each measure is taken for the full loop (one gradient step per env step, the paper's setting) and for a
collection-only loop (``learning_starts`` past the end: no gradient step at all, the worst case for the
fraction), with episodes of ``--episode-steps`` steps (one bandit update per episode).

Usage: ``python benchmarks/callback_overhead.py [--steps 1000] [--repeats 5] [--json out.json]``
"""

import argparse
import json
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback

from sb3_road.common.buffers import MixedReplayBuffer
from sb3_road.common.callbacks import ROADCallback
from sb3_road.common.datasets import OfflineDataset


def random_dataset(n: int, seed: int) -> OfflineDataset:
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    observations = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    return OfflineDataset.from_arrays(
        observations=observations,
        actions=rng.uniform(-2, 2, size=(n, 1)).astype(np.float32),
        rewards=rng.uniform(-16, 0, size=n).astype(np.float32),
        terminals=np.zeros(n, dtype=bool),
        timeouts=(np.arange(n) % 200) == 199,
        next_observations=rng.uniform(-1, 1, size=(n, 3)).astype(np.float32),
    ).clip_actions(env.action_space)


def make_model(dataset: OfflineDataset, episode_steps: int, learning_starts: int, seed: int) -> SAC:
    return SAC(
        "MlpPolicy",
        gym.make("Pendulum-v1", max_episode_steps=episode_steps),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=dataset, offline_fraction=0.5),
        learning_starts=learning_starts,
        batch_size=256,
        policy_kwargs=dict(net_arch=[256, 256]),
        seed=seed,
        device="cpu",
    )


def timed(callback: BaseCallback) -> list[int]:
    """Wrap the hooks SB3 calls with a timer; the returned one-element list accumulates nanoseconds."""
    spent = [0]
    for name in ("on_training_start", "on_step", "on_rollout_start", "on_rollout_end", "on_training_end"):
        method = getattr(callback, name)

        def wrapper(*args, _method=method, **kwargs):
            start = time.perf_counter_ns()
            result = _method(*args, **kwargs)
            spent[0] += time.perf_counter_ns() - start
            return result

        setattr(callback, name, wrapper)
    return spent


def run(steps: int, episode_steps: int, train: bool, repeats: int) -> dict:
    dataset = random_dataset(10_000, seed=0)
    learning_starts = 100 if train else steps + 1
    hook_fractions, base_fractions, net_fractions, with_times, without_times, updates = [], [], [], [], [], []
    for repeat in range(repeats):
        # interleave with / without to spread drifts of the machine over both
        model = make_model(dataset, episode_steps, learning_starts, seed=repeat)
        base_callback = ConvertCallback(None)  # what SB3 builds when learn() gets no callback
        base_spent = timed(base_callback)
        start = time.perf_counter()
        model.learn(steps, callback=base_callback)
        elapsed_without = time.perf_counter() - start
        without_times.append(elapsed_without)
        base_fractions.append(base_spent[0] * 1e-9 / elapsed_without)

        model = make_model(dataset, episode_steps, learning_starts, seed=repeat)
        callback = ROADCallback(seed=repeat)
        spent = timed(callback)
        start = time.perf_counter()
        model.learn(steps, callback=callback)
        elapsed = time.perf_counter() - start
        with_times.append(elapsed)
        hook_fractions.append(spent[0] * 1e-9 / elapsed)
        net_fractions.append(spent[0] * 1e-9 / elapsed - base_fractions[-1])
        updates.append(len(callback.history))
    median_with, median_without = statistics.median(with_times), statistics.median(without_times)
    return {
        "steps": steps,
        "episode_steps": episode_steps,
        "gradient_steps_per_env_step": 1 if train else 0,
        "repeats": repeats,
        "bandit_updates_per_run": statistics.median(updates),
        "loop_us_per_step_without_callback": 1e6 * median_without / steps,
        "loop_us_per_step_with_callback": 1e6 * median_with / steps,
        "hooks_fraction_median": statistics.median(hook_fractions),
        "hooks_fraction_max": max(hook_fractions),
        "baseline_hooks_fraction_median": statistics.median(base_fractions),
        "net_fraction_median": statistics.median(net_fractions),
        "net_fraction_max": max(net_fractions),
        "hooks_us_per_step_median": 1e6
        * statistics.median(f * t for f, t in zip(hook_fractions, with_times, strict=True))
        / steps,
        "ab_fraction": (median_with - median_without) / median_without,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="env steps per run")
    parser.add_argument("--repeats", type=int, default=5, help="runs per setting (the median is reported)")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    th.set_num_threads(1)
    results = []
    for train in (True, False):
        for episode_steps in (200, 20):
            steps = args.steps if train else 10 * args.steps
            result = run(steps, episode_steps, train, args.repeats)
            results.append(result)
            print(
                f"{'full loop' if train else 'collection only':>15} | episodes of {episode_steps:3d} steps | "
                f"loop {result['loop_us_per_step_without_callback']:8.1f} us/step | "
                f"hooks {result['hooks_us_per_step_median']:5.2f} us/step = {100 * result['hooks_fraction_median']:.3f}% "
                f"(SB3's empty callback {100 * result['baseline_hooks_fraction_median']:.3f}%, "
                f"net {100 * result['net_fraction_median']:.3f}%, max {100 * result['net_fraction_max']:.3f}%) | "
                f"A/B {100 * result['ab_fraction']:+.2f}%",
                flush=True,
            )
    machine = {"python": platform.python_version(), "torch": th.__version__, "cpu": platform.processor() or platform.machine()}
    if args.json:
        with open(args.json, "w") as file_handler:
            json.dump({"machine": machine, "results": results}, file_handler, indent=2)


if __name__ == "__main__":
    main()
