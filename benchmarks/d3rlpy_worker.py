"""
Timing worker for d3rlpy's CalQL, run by ``benchmarks/speed.py`` inside its own virtual environment
(``benchmarks/.venv-d3rlpy``, with d3rlpy 2.8.1, which pins gymnasium 1.0 and so never enters sb3_road's).

Protocol: one JSON object per line on stdin, ``{"qf": [256, 256], "steps": 20}``; for each, one JSON line on
stdout, ``{"steps_per_s": ..., "steps": ...}``. The algorithm of each ``qf`` is built once and trained further by
each request. Timing: ``fit()`` with no logging, no evaluators, no progress bar, from the first gradient step's
end to the last one's (the per-call set-up of ``fit`` is left out, in d3rlpy's favour).
"""

import argparse
import json
import sys
import time

import numpy as np
import torch

OBS_DIM, ACT_DIM = 39, 28


def make_dataset(n: int, seed: int, episode_length: int = 200):
    import d3rlpy

    rng = np.random.default_rng(seed)
    timeouts = (np.arange(n) % episode_length == episode_length - 1).astype(np.float32)
    return d3rlpy.dataset.MDPDataset(
        observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        actions=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        rewards=rng.standard_normal(n).astype(np.float32),
        terminals=np.zeros(n, dtype=np.float32),
        timeouts=timeouts,
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
    )


def make_algo(qf: list[int], dataset, seed: int):
    import d3rlpy

    d3rlpy.seed(seed)
    config = d3rlpy.algos.CalQLConfig(
        actor_encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=[256, 256]),
        critic_encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=list(qf)),
        batch_size=256,
        n_action_samples=10,
        conservative_weight=5.0,
        alpha_threshold=0.8,  # Lagrange on (d3rlpy always learns alpha), target gap 0.8
        actor_learning_rate=1e-4,
        critic_learning_rate=3e-4,
    )
    algo = config.create(device="cpu:0")
    algo.build_with_dataset(dataset)
    return algo


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, required=True)
    parser.add_argument("--dataset-size", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import d3rlpy

    dataset = make_dataset(args.dataset_size, args.seed)
    algos = {}
    print(json.dumps({"ready": True, "d3rlpy": d3rlpy.__version__, "torch": torch.__version__}), flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        key = tuple(request["qf"])
        if key not in algos:
            algos[key] = make_algo(list(key), dataset, args.seed)
        algo = algos[key]
        stamps: list[float] = []
        steps = int(request["steps"])

        def stamp(algo_, epoch, total_step, stamps=stamps):
            stamps.append(time.perf_counter())

        algo.fit(
            dataset,
            n_steps=steps + 1,
            n_steps_per_epoch=steps + 1,
            logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
            show_progress=False,
            save_interval=10**9,
            evaluators=None,
            callback=stamp,
        )
        elapsed = stamps[-1] - stamps[0]
        print(json.dumps({"steps_per_s": (len(stamps) - 1) / elapsed, "steps": len(stamps) - 1}), flush=True)


if __name__ == "__main__":
    main()
