"""
Steps/s of the paper's CalQL / CQL configuration on a GPU (or any device): a short script for the few minutes of
device time a session may get. Never part of CI.

Usage: ``python benchmarks/gpu_step.py [--device cuda] [--steps 300] [--repeats 3]``

Measures, for Q 256x2 and 256x4, fp32 (with TF32 matmuls allowed, as ``torch.set_float32_matmul_precision("high")``
does) and bf16 autocast, the median steps/s of ``pretrain`` (the buffer keeps the offline data on the device and
samples it there). Prints one JSON line per measurement and writes ``$OUT/gpu_step.json`` when ``$OUT`` is set.
"""

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch as th

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from profile_step import synthetic_dataset  # noqa: E402
from speed import CONFIGS, make_model  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--algos", default="CalQL,CQL")
    args = parser.parse_args()
    device = th.device(args.device)
    info = {"device": str(device), "torch": th.__version__}
    if device.type == "cuda":
        info["gpu"] = th.cuda.get_device_name(device)
        th.set_float32_matmul_precision("high")
    print(json.dumps(info), flush=True)
    dataset = synthetic_dataset(100_000)
    results = []
    for name, qf in CONFIGS.items():
        for algo in args.algos.split(","):
            for precision in ("fp32", "bf16"):
                model = make_model(algo, qf, precision, dataset, device=args.device)
                model.pretrain(20, log_interval=10**9)  # warm-up (kernel selection, allocator)
                rates = []
                for _ in range(args.repeats):
                    if device.type == "cuda":
                        th.cuda.synchronize()
                    start = time.perf_counter()
                    model.pretrain(args.steps, log_interval=10**9)  # its one .tolist() per call synchronises
                    rates.append(args.steps / (time.perf_counter() - start))
                results.append(
                    {
                        "config": name,
                        "algo": algo,
                        "precision": precision,
                        "steps_per_s": statistics.median(rates),
                        "all": rates,
                    }
                )
                print(json.dumps(results[-1]), flush=True)
                del model
    out = os.environ.get("OUT")
    if out:
        Path(out, "gpu_step.json").write_text(json.dumps({"info": info, "results": results}, indent=2))


if __name__ == "__main__":
    main()
