"""
A/B of flushing subnormal floats to zero on CPU (``torch.set_flush_denormal``) in the CQL / Cal-QL gradient step.

A short benchmark from freshly initialised networks (``speed.py``) never meets subnormal numbers; a real pre-training
does. As the critics learn, the Q-values of some sampled actions fall far below the largest one of their state, and
the regulariser's log-sum-exp gives them softmax weights below 1.2e-38, the smallest normal fp32 number. Those
subnormal gradients enter the critics' backward matmuls, where x86 CPUs compute on them many times slower.
Flushing them to zero changes nothing above that range.

The benchmark pre-trains one Cal-QL model on a real dataset for ``--warmup`` steps, with the environment's entry of
``zoo_configs/calql.yml`` (the authors' settings, as ``sb3-road train`` builds it) and the study's CPU networks and
4 sampled actions, saves it, and then, in ``--rounds`` rounds, reloads that state and times ``--steps``
more steps with flushing off and on (the order alternates from round to round, so that the shared CPU's load falls on
both alike). It reports how many entries of the Q-values' gradient (what the critics' backward receives) are subnormal in one
step after the warm-up, the median steps/s of each setting, and their ratio.

Usage (from the repository root; the dataset is made with ``sb3-road collect door-cloned``)::

    python benchmarks/denormals.py [--warmup 1500] [--steps 300] [--rounds 5] [--qf 128,128]
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch as th

from sb3_road import CalQL
from sb3_road.config import build_model
from sb3_road.common.precision import subnormal_count
from sb3_road.cql import policies

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def build(args: argparse.Namespace) -> CalQL:
    """The model that ``sb3-road train zoo_configs/calql.yml --env ENV`` builds (the authors' per-domain settings), with
    the study's cpu-preset actions (4) and the given critic, fp32 or bf16, flushing off"""
    qf = [int(width) for width in args.qf.split(",")]
    overrides = {
        "algo": "calql",
        "dataset": args.dataset,
        "policy_kwargs": dict(net_arch=dict(pi=[256, 256], qf=qf), orthogonal_init=True),
        "cql_n_actions": 4,
        "precision": args.precision,
        "flush_denormal": False,
        "device": "cpu",
        "seed": 0,
    }
    model, _, _ = build_model(ROOT / "zoo_configs" / "calql.yml", overrides, env_id=args.env)
    return model


def steps_per_s(model: CalQL, state: str, flush: bool, steps: int) -> float:
    model.set_parameters(state, exact_match=True, device="cpu")
    model.flush_denormal = flush
    model.pretrain(3, log_interval=10**9)
    start = time.perf_counter()
    model.pretrain(steps, log_interval=10**9)
    return steps / (time.perf_counter() - start)


def subnormal_q_gradients(model: CalQL) -> tuple[int, int]:
    """:return: subnormal and all entries of the Q-value gradients that the critics' backward gets in one step"""
    counts = [0, 0]
    backward = policies._FusedEnsembleMLP.backward

    def counting_backward(ctx, grad_q):  # the fused critic's backward, counting its input first
        counts[0] += subnormal_count(grad_q)
        counts[1] += grad_q.numel()
        return backward(ctx, grad_q)

    policies._FusedEnsembleMLP.backward = staticmethod(counting_backward)
    try:
        model.pretrain(1, log_interval=10**9)
    finally:
        policies._FusedEnsembleMLP.backward = staticmethod(backward)
    return counts[0], counts[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="sb3_road/door-binary-v0")
    parser.add_argument("--dataset", default="sb3_road/door-cloned-v0")
    parser.add_argument("--warmup", type=int, default=1500, help="pre-training steps before the measurements")
    parser.add_argument("--steps", type=int, default=300, help="steps timed per measurement")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--qf", default="128,128", help="critic widths")
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="JSON file of the results (default benchmarks/results/denormals-*.json)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    model = build(args)
    model.pretrain(args.warmup, log_interval=10**9)
    subnormal, total = subnormal_q_gradients(model)
    results: dict[str, list[float]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as folder:
        state = str(Path(folder) / "warm.zip")
        model.save(state)
        for round_index in range(args.rounds):
            order = (False, True) if round_index % 2 == 0 else (True, False)
            for flush in order:
                results["on" if flush else "off"].append(steps_per_s(model, state, flush, args.steps))
            print(f"round {round_index + 1}: off {results['off'][-1]:.1f}, on {results['on'][-1]:.1f} steps/s", flush=True)
    off, on = statistics.median(results["off"]), statistics.median(results["on"])
    summary = {
        "env": args.env,
        "dataset": args.dataset,
        "qf": args.qf,
        "precision": args.precision,
        "threads": args.threads,
        "warmup": args.warmup,
        "steps": args.steps,
        "rounds": args.rounds,
        "subnormal_q_gradient_entries": subnormal,
        "q_gradient_entries": total,
        "steps_per_s": results,
        "median_off": off,
        "median_on": on,
        "ratio_on_over_off": on / off,
    }
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out = Path(args.out) if args.out else HERE / "results" / f"denormals-{stamp}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"subnormal entries of the Q-value gradients after {args.warmup} steps: {subnormal} of {total}")
    print(f"median steps/s: flush off {off:.1f}, on {on:.1f}; ratio {on / off:.2f} -> {out}")


if __name__ == "__main__":
    main()
