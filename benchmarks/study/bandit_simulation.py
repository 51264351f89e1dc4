"""
How ROAD's bandit behaves on its own, with the study's and the paper's numbers of rounds (issue 10).

No RL here: each arm m has a fixed probability of success, and a round's reward is the success (0 or 1) of one
episode, as on the binary tasks with the default interval of one episode. The strategies are sb3_road's own
(the mixing specs ``road:bonus=paper``: Eq. 3 as printed, ``road:bonus=ucb1`` and ``uniform``, read by
``parse_mixing_spec``). For each
number of rounds it reports, over many repetitions, the share of pulls of the best arm and the regret per round
against always pulling it.

    python benchmarks/study/bandit_simulation.py --out benchmarks/study/results/bandit_simulation.json

``--specs`` simulates other mixing specs in place of the three, e.g. the sensitivity to c of both readings:

    python benchmarks/study/bandit_simulation.py --specs road:bonus=paper:c=0.1 road:bonus=ucb1:c=0.1 ... \
        --out benchmarks/study/results/bandit_simulation_c.json

The default arm probabilities are an assumption (a gap of 0.1 between the best arm and the next), not a
measurement. ``--success`` takes measured ones instead, e.g. the arms' mean reward per round in the fixed-ratio runs
of one study cell (``arm_gaps.py``, ``results/arm_gaps.csv``):

    python benchmarks/study/bandit_simulation.py --success 0.304 0.361 0.440 0.506 0.524 --rounds 15 1000 \
        --out benchmarks/study/results/bandit_simulation_calql_large_arms.json
"""

import argparse
import json
import time

import numpy as np

from sb3_road.mixing import TrainingProgress, parse_mixing_spec

ARMS = (0.1, 0.2, 0.3, 0.4, 0.5)
DEFAULT_SPECS = ("road:bonus=paper", "road:bonus=ucb1", "uniform")


def simulate(spec: str, success: np.ndarray, rounds: int, repetitions: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    best = int(np.argmax(success))
    best_share, regret = [], []
    for repetition in range(repetitions):
        strategy, _ = parse_mixing_spec(spec, seed=seed + repetition)
        progress = TrainingProgress(0, rounds)
        pulls = np.zeros(len(ARMS))
        total = 0.0
        for _ in range(rounds):
            arm = ARMS.index(round(strategy.choose(progress), 6))
            reward = float(rng.random() < success[arm])
            strategy.update(reward)
            pulls[arm] += 1
            total += reward
        best_share.append(pulls[best] / rounds)
        regret.append(success[best] - total / rounds)
    return {
        "best_arm_share": float(np.mean(best_share)),
        "best_arm_share_se": float(np.std(best_share, ddof=1) / np.sqrt(repetitions)),
        "regret_per_round": float(np.mean(regret)),
        "regret_per_round_se": float(np.std(regret, ddof=1) / np.sqrt(repetitions)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--success", type=float, nargs=5, default=[0.4, 0.5, 0.6, 0.5, 0.4], help="per arm 0.1..0.5")
    parser.add_argument("--rounds", type=int, nargs="*", default=[50, 500, 5000])
    parser.add_argument("--repetitions", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--specs", nargs="+", default=list(DEFAULT_SPECS), help="bandit specs over the arms 0.1..0.5 (road, uniform, ...)"
    )
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    for spec in args.specs:
        try:
            strategy, _ = parse_mixing_spec(spec, seed=args.seed)
        except ValueError as error:
            parser.error(f"--specs {spec!r}: {error}")
        if tuple(getattr(strategy, "arms", None) or ()) != ARMS:
            parser.error(
                f"--specs {spec!r} is not a bandit over the arms {ARMS}; give a strategy with those arms (road, uniform, ...)"
            )
    success = np.asarray(args.success)
    if np.any((success < 0) | (success > 1)):
        parser.error(f"--success {' '.join(map(str, args.success))}: each arm's success is a probability, in [0, 1].")
    start = time.time()
    rows = []
    for rounds in args.rounds:
        for spec in args.specs:
            row = {"spec": spec, "rounds": rounds, **simulate(spec, success, rounds, args.repetitions, args.seed)}
            rows.append(row)
            print(
                f"{spec:22s} {rounds:6d} rounds: best arm {row['best_arm_share']:.3f} ± {row['best_arm_share_se']:.3f} "
                f"of pulls, regret {row['regret_per_round']:.3f} ± {row['regret_per_round_se']:.3f} per round",
                flush=True,
            )
    if args.out:
        with open(args.out, "w") as file:
            json.dump({"success": args.success, "repetitions": args.repetitions, "rows": rows,
                       "wall_time_s": round(time.time() - start, 1)}, file, indent=1)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
