"""
How long one evaluation of ``sb3-road train`` takes: the :class:`~sb3_road.training.Evaluator` (its episodes side by
side in ``eval_envs`` copies of the environment, one batched policy call per step) against SB3's
``evaluate_policy`` on a single environment (one policy call per episode step), which the Evaluator used before.

Both evaluate the same policy (a Cal-QL actor of the study's ``cpu`` preset: 256-256, untrained, so that every
episode runs to the time limit, the worst case) for the same number of episodes, deterministic, on one torch thread.
Each measure is the median of ``--repeats`` runs; the ratio is computed within each repeat.

Run from the repository root::

    PYTHONPATH=. MINARI_DATASETS_PATH=... python benchmarks/eval_speed.py --repeats 3 --json benchmarks/results/eval_speed.json
"""

import argparse
import json
import platform
import statistics
import time

import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_road.config import build_model, resolve_config
from sb3_road.training import Evaluator


def measure(env_id: str, dataset: str, episodes: int, repeats: int) -> dict:
    config = resolve_config(
        dict(
            env=env_id,
            dataset=dataset,
            algo="calql",
            policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=[64, 64])),
            eval_episodes=episodes,
            device="cpu",
        )
    )
    model, _, info = build_model(config)
    batched = Evaluator(info, episodes, seed=0)
    single = Monitor(info.make_env())
    single.reset(seed=0)
    rows = []
    for repeat in range(repeats):
        start = time.perf_counter()
        batched(model, step=repeat)
        batched_s = time.perf_counter() - start
        start = time.perf_counter()
        _, lengths = evaluate_policy(model, single, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True)
        single_s = time.perf_counter() - start
        rows.append(
            {"evaluator_s": batched_s, "single_env_s": single_s, "speedup": single_s / batched_s, "steps": sum(lengths)}
        )
    batched.close()
    single.close()
    return {
        "env": env_id,
        "episodes": episodes,
        "eval_envs": batched.env.num_envs,
        "repeats": rows,
        "median_evaluator_s": statistics.median(r["evaluator_s"] for r in rows),
        "median_single_env_s": statistics.median(r["single_env_s"] for r in rows),
        "median_speedup": statistics.median(r["speedup"] for r in rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument(
        "--task",
        nargs=2,
        action="append",
        metavar=("ENV", "DATASET"),
        help="an environment and its dataset (default: the study's PointMaze large and door tasks)",
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    tasks = args.task or [
        ("sb3_road/PointMaze-Large-Eval-v0", "sb3_road/pointmaze-large-diverse-v0"),
        ("sb3_road/door-binary-v0", "sb3_road/door-cloned-v0"),
    ]
    results = []
    for env_id, dataset in tasks:
        result = measure(env_id, dataset, args.episodes, args.repeats)
        results.append(result)
        print(
            f"{env_id}: {result['episodes']} episodes in {result['eval_envs']} copies "
            f"{result['median_evaluator_s']:.1f} s, single env {result['median_single_env_s']:.1f} s, "
            f"median speed-up {result['median_speedup']:.2f}x"
        )
    if args.json:
        meta = {
            "python": platform.python_version(),
            "torch": th.__version__,
            "cpu": platform.processor() or platform.machine(),
        }
        with open(args.json, "w") as file:
            json.dump({"meta": meta, "results": results}, file, indent=2)


if __name__ == "__main__":
    main()
