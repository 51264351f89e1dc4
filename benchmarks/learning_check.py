"""
Does the bf16 fast path learn what fp32 learns? Cal-QL offline pre-training on the PointEnv task of
``tests/conftest.py`` (its dataset maker: 20 noisy goal-directed episodes), fp32 against bf16, several seeds.

Usage (from the repository root)::

    python benchmarks/learning_check.py [--seeds 0 1 2] [--steps 1500]

Reports per seed and precision: the normalized score (success rate over 20 deterministic episodes, the
dataset's reference scores being 0 and 1) every ``--every`` gradient steps, the critic's mean Q on the
dataset's (s, a) and the mean
Monte-Carlo return-to-go there (the Q scale), and the wall time. Rewards go through the antmaze transform of
the Cal-QL code (``reward_scale=10, reward_bias=-5``), so that Q-values reach tens (about -50 here) and the
output layer's precision matters. Writes ``benchmarks/results/learning-<UTC time>.json``.
"""

import argparse
import datetime
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402

from sb3_road import CalQL  # noqa: E402
from tests.conftest import PointEnv, make_point_dataset  # noqa: E402


def checkpoints(steps: int, every: int) -> list[int]:
    return sorted({*range(every, steps, every), steps})


def run(seed: int, precision: str, steps: int, every: int) -> dict:
    dataset = make_point_dataset()
    env = PointEnv()
    model = CalQL(
        "MlpPolicy",
        env,
        replay_buffer_kwargs=dict(dataset=dataset),
        policy_kwargs=dict(net_arch=[64, 64]),
        cql_min_q_weight=1.0,
        batch_size=128,
        reward_scale=10.0,
        reward_bias=-5.0,
        precision=precision,
        device="cpu",
        seed=seed,
    )
    curve = {}
    seconds = 0.0
    done = 0
    for checkpoint in checkpoints(steps, every):
        start = time.perf_counter()
        model.pretrain(checkpoint - done, log_interval=10**9)
        seconds += time.perf_counter() - start
        done = checkpoint
        success, _ = evaluate_policy(model, env, n_eval_episodes=20, deterministic=True)
        curve[checkpoint] = float(dataset.normalized_score(success))
    buffer = model.replay_buffer
    with th.no_grad():
        data = {key: th.as_tensor(value) for key, value in buffer._offline.items()}  # type: ignore[union-attr]
        q = model.critic.q_values(data["observations"], data["actions"]).min(dim=0).values
    finite = th.isfinite(data["mc_returns"])
    return {
        "seed": seed,
        "precision": precision,
        "normalized_score": curve[steps],
        "score_curve": curve,
        "mean_q_dataset": float(q.mean()),
        "mean_mc_return_dataset": float(data["mc_returns"][finite].mean()),
        "seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--every", type=int, default=250, help="evaluate every this many gradient steps")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    started = datetime.datetime.now(datetime.timezone.utc)
    runs = []
    for seed in args.seeds:
        for precision in ("fp32", "bf16"):
            runs.append(run(seed, precision, args.steps, args.every))
            print(json.dumps(runs[-1]), flush=True)
    summary = {}
    for precision in ("fp32", "bf16"):
        chosen = [r for r in runs if r["precision"] == precision]
        summary[precision] = {
            key: (
                statistics.mean(r[key] for r in chosen),
                statistics.stdev(r[key] for r in chosen) if len(chosen) > 1 else 0.0,
            )
            for key in ("normalized_score", "mean_q_dataset", "seconds")
        }
    result = {"started_utc": started.isoformat(timespec="seconds"), "args": vars(args), "runs": runs, "summary": summary}
    out = HERE / "results" / f"learning-{started.strftime('%Y%m%dT%H%M%SZ')}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print("| precision | normalized score (mean ± sd) | mean Q on dataset (mean ± sd) | seconds per run |")
    print("| --- | --- | --- | --- |")
    for precision, values in summary.items():
        score, q, seconds = values["normalized_score"], values["mean_q_dataset"], values["seconds"]
        print(f"| {precision} | {score[0]:.2f} ± {score[1]:.2f} | {q[0]:.2f} ± {q[1]:.2f} | {seconds[0]:.0f} |")
    print("\nnormalized score along pre-training (mean over seeds):")
    print("| precision | " + " | ".join(f"{c} steps" for c in checkpoints(args.steps, args.every)) + " |")
    print("| --- |" + " --- |" * len(checkpoints(args.steps, args.every)))
    for precision in ("fp32", "bf16"):
        chosen = [r for r in runs if r["precision"] == precision]
        means = [statistics.mean(r["score_curve"][c] for r in chosen) for c in checkpoints(args.steps, args.every)]
        print(f"| {precision} | " + " | ".join(f"{m:.2f}" for m in means) + " |")
    print(
        "per seed: "
        + str([(r["seed"], r["precision"], round(r["normalized_score"], 2), round(r["mean_q_dataset"], 2)) for r in runs])
    )
    print(f"mean MC return on the dataset: {runs[0]['mean_mc_return_dataset']:.2f}; raw data: {out}")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
