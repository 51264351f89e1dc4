"""
A/B of sb3_road's allocator setting (``sb3_road/common/allocator.py``): the same CalQL step with glibc's default
malloc behaviour (``SB3_ROAD_MALLOC_TUNING=0``) and with freed memory kept mapped (the default).

The setting is process-wide, so each measurement is a fresh process; the two settings take turns in every round so
that the shared CPU's load falls on both alike. Reports the median steps/s and page faults per step of each.

Usage (from the repository root)::

    python benchmarks/malloc_ab.py [--rounds 5] [--threads 1] [--qf 256,256,256,256] [--precision bf16]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {here!r})
import torch as th
from profile_step import DoorSizedEnv, synthetic_dataset
from sb3_road import CalQL
from sb3_road.common import allocator

th.set_num_threads({threads})
model = CalQL(
    "MlpPolicy",
    DoorSizedEnv(),
    replay_buffer_kwargs=dict(dataset=synthetic_dataset(20_000)),
    policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf={qf})),
    precision={precision!r},
    cql_lagrange=True,
    device="cpu",
    seed=0,
)
model.pretrain(5, log_interval=10**9)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
start = time.perf_counter()
model.pretrain({steps}, log_interval=10**9)
elapsed = time.perf_counter() - start
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
print(json.dumps(dict(applied=allocator._applied, steps_per_s={steps} / elapsed, faults_per_step=faults / {steps})))
"""


def measure(tuning: bool, args: argparse.Namespace) -> dict:
    code = CHILD.format(here=str(HERE), threads=args.threads, qf=args.qf, precision=args.precision, steps=args.steps)
    env = {**os.environ, "SB3_ROAD_MALLOC_TUNING": "1" if tuning else "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--qf", default="256,256,256,256")
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--json", help="write the raw results here")
    args = parser.parse_args()
    args.qf = [int(x) for x in args.qf.split(",")]
    samples: dict[str, list[dict]] = {"tuned": [], "glibc default": []}
    for round_index in range(args.rounds):
        for name, tuning in (("tuned", True), ("glibc default", False)):
            samples[name].append(measure(tuning, args))
        latest = ", ".join(f"{name} {runs[-1]['steps_per_s']:.2f}" for name, runs in samples.items())
        print(f"round {round_index + 1}/{args.rounds}: {latest} steps/s", flush=True)
    summary = {
        name: {
            "applied": runs[0]["applied"],
            "median_steps_per_s": statistics.median(run["steps_per_s"] for run in runs),
            "median_faults_per_step": statistics.median(run["faults_per_step"] for run in runs),
        }
        for name, runs in samples.items()
    }
    ratio = summary["tuned"]["median_steps_per_s"] / summary["glibc default"]["median_steps_per_s"]
    print(json.dumps(summary, indent=2))
    print(f"tuned / default: {ratio:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "samples": samples, "summary": summary}, indent=2))


if __name__ == "__main__":
    main()
