"""
``sb3-road demo``: the README's main job on the embedded default, in a few minutes on 2 CPU cores, with no download.

1. Make (or reuse) a small PointMaze "diverse" dataset in the local Minari store (``sb3-road collect``'s code).
2. Run Cal-QL with ROAD and Cal-QL with a fixed mixing ratio of 0.5, same seed, same budget.
3. Plot the normalized-score curves and ROAD's mixing ratios, and print where everything went.

The networks and step counts are small so that it finishes quickly; the scores show that the pipeline works,
not the paper's results.
"""

import argparse
import os
from typing import Any

#: The demo's hyper-parameters (Table 1's structure, scaled down for a CPU).
DEMO_CONFIG: dict[str, Any] = {
    "algo": "calql",
    "batch_size": 64,
    "buffer_size": 100_000,
    "learning_starts": 0,
    "actor_learning_rate": 1e-4,
    "critic_learning_rate": 3e-4,
    "cql_n_actions": 4,
    "cql_min_q_weight": 5.0,
    "policy_kwargs": {"net_arch": {"pi": [64, 64], "qf": [64, 64]}},
}

#: The two methods compared: run name -> mixing spec.
DEMO_METHODS = {"road": "road", "fixed-0.5": "fixed:0.5"}


def demo_dataset(maze: str, steps: int, seed: int, progress_bar: bool) -> tuple[str, bool]:
    """
    Make the demo's dataset unless the local Minari store has it.

    :param maze: ``umaze``, ``medium`` or ``large``
    :param steps: transitions
    :param seed: seed of the collection
    :param progress_bar: show the collection's progress bar
    :return: ``(dataset id, whether it was reused)``
    """
    from sb3_road.datasets.cli import collect
    from sb3_road.datasets.writer import dataset_exists

    dataset_id = f"sb3_road/pointmaze-{maze}-diverse-demo{steps}-s{seed}-v0"
    if dataset_exists(dataset_id):
        return dataset_id, True
    collect(f"pointmaze-{maze}-diverse", steps=steps, seed=seed, dataset_id=dataset_id, progress_bar=progress_bar)
    return dataset_id, False


def run_demo(args: argparse.Namespace) -> dict[str, Any]:
    """
    :param args: the parsed ``sb3-road demo`` arguments
    :return: ``{"dataset": id, "runs": {name: RunResult}, "figures": [paths]}``
    """
    from sb3_road.config import parse_overrides, resolve_config
    from sb3_road.envs import maze_env_id
    from sb3_road.plots import plot
    from sb3_road.training import check_out_dir, format_summary, train_run

    out = os.path.abspath(args.out)
    progress_bar = not args.no_progress
    env_id = maze_env_id("point", args.maze)
    base = {
        **DEMO_CONFIG,
        "env": env_id,
        "offline_steps": args.offline_steps,
        "online_steps": args.online_steps,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "seed": args.seed,
        **({"device": args.device} if args.device else {}),
        **parse_overrides(args.param),
    }
    resolve_config({**base, "dataset": "unchecked", "mixing": "road"})  # bad -p keys fail before any work
    if args.dataset_steps < 1:
        raise ValueError(f"--dataset-steps must be at least 1, got {args.dataset_steps}.")
    for name in DEMO_METHODS:
        check_out_dir(os.path.join(out, name))

    dataset_id, reused = demo_dataset(args.maze, args.dataset_steps, args.seed, progress_bar)
    print(f"dataset: {dataset_id} ({'reused from' if reused else 'written to'} the local Minari store)")
    results = {}
    for name, spec in DEMO_METHODS.items():
        print(f"\n=== Cal-QL + {spec} ===")
        results[name] = train_run(
            {**base, "dataset": dataset_id, "mixing": spec}, out=os.path.join(out, name), progress_bar=progress_bar
        )
        print(format_summary(results[name]))
    run_dirs = [results[name].out for name in DEMO_METHODS]
    figures = [os.path.join(out, "curves.png"), os.path.join(out, "mixing.png")]
    plot(run_dirs, figures[0], kind="curves")
    plot([results["road"].out], figures[1], kind="mixing")

    print("\n=== demo: Cal-QL on", env_id, "===")
    for name, result in results.items():
        print(f"  {name:10s} normalized score after offline {result.evaluations[0][1]:.3f}, final {result.final_score:.3f}")
    print(f"runs:    {', '.join(run_dirs)}")
    print(f"figures: {figures[0]} (scores, {os.path.splitext(figures[0])[0]}.csv), {figures[1]} (ROAD's mixing ratio)")
    print(f"dataset: {dataset_id} in {os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')}")
    return {"dataset": dataset_id, "runs": results, "figures": figures}
