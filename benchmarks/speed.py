"""
Speed benchmark of sb3_road's CQL / Cal-QL gradient step against d3rlpy's CalQL, on this machine, in one run.

One command (from the repository root)::

    python benchmarks/speed.py

The first run creates ``benchmarks/.venv-d3rlpy`` (git-ignored) with d3rlpy 2.8.1 and the same torch as the
project's; d3rlpy never enters sb3_road's own environment. Then, interleaved in rounds so that the shared CPU's
load hits every implementation alike, it measures:

- d3rlpy ``CalQL.fit`` steps/s (as it runs by default, and again with the glibc malloc settings that sb3_road
  applies to its own process, see ``sb3_road/common/allocator.py``) and sb3_road ``CalQL`` / ``CQL``
  ``pretrain`` steps/s, fp32 and bf16, for Q 256x2 and Q 256x4 (policy 256x2, batch 256, 10 actions, Lagrange on,
  Adroit-door sizes obs 39, act 28);
- the machine's fp32 and bf16 matmul rate (GFLOP/s) and the share of it each step reaches (FLOPs counted by
  ``torch.utils.flop_counter`` on one step);
- ``MixedReplayBuffer.sample(256)`` against SB3's ``ReplayBuffer.sample(256)`` on 1M transitions;
- the peak RSS of a 1M-transition offline dataset loaded into a MixedReplayBuffer, against its raw arrays;
- the online loop's time per environment step outside the gradient step.

Results: ``benchmarks/results/speed-<UTC time>.json`` and a markdown table on stdout; ``--update-readme``
writes the table into ``benchmarks/README.md`` between its ``speed:begin`` / ``speed:end`` markers.
"""

import argparse
import datetime
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from d3rlpy_venv import ensure_d3rlpy_venv  # noqa: E402
from profile_step import ACT_DIM, OBS_DIM, DoorSizedEnv, synthetic_dataset  # noqa: E402

from sb3_road.common import allocator  # noqa: E402

CONFIGS = {"256x2": [256, 256], "256x4": [256, 256, 256, 256]}
# d3rlpy run a second time with the allocator settings sb3_road applies to itself (glibc reads them from these
# variables at start-up), so that the table shows how much of the ratio is the allocator and how much the step
D3RLPY_TUNED = "d3rlpy CalQL, sb3_road's malloc settings"
MALLOC_TUNED_ENV = {
    "MALLOC_MMAP_THRESHOLD_": str(allocator.MMAP_THRESHOLD),
    "MALLOC_TRIM_THRESHOLD_": str(allocator.TRIM_THRESHOLD),
    "MALLOC_TOP_PAD_": str(allocator.TOP_PAD),
}


class D3rlpyWorker:
    """A long-lived d3rlpy process (``d3rlpy_worker.py``) that trains on request and reports steps/s."""

    def __init__(self, threads: int, malloc_tuned: bool = False):
        env = dict(os.environ)
        if malloc_tuned:
            env.update(MALLOC_TUNED_ENV)
        self.process = subprocess.Popen(
            [str(ensure_d3rlpy_venv()), str(HERE / "d3rlpy_worker.py"), "--threads", str(threads)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        self.info = self._read()

    def _read(self) -> dict:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith("{"):  # d3rlpy logs its own lines to stdout too
                return json.loads(line)
        raise RuntimeError("the d3rlpy worker stopped; run benchmarks/d3rlpy_worker.py by hand to see why")

    def steps_per_s(self, qf: list[int], steps: int) -> float:
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps({"qf": qf, "steps": steps}) + "\n")
        self.process.stdin.flush()
        return float(self._read()["steps_per_s"])

    def close(self) -> None:
        if self.process.stdin is not None:
            self.process.stdin.close()
        self.process.wait(timeout=60)


# ---------------------------------------------------------------------------------------------- sb3_road steps
def make_model(algo: str, qf: list[int], precision: str, dataset, seed: int = 0, device: str = "cpu", **kwargs):
    from sb3_road import CQL, CalQL

    cls = {"CalQL": CalQL, "CQL": CQL}[algo]
    return cls(
        "MlpPolicy",
        DoorSizedEnv(),
        replay_buffer_kwargs=dict(dataset=dataset),
        policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=list(qf))),
        precision=precision,
        cql_lagrange=True,
        cql_n_actions=10,
        batch_size=256,
        device=device,
        seed=seed,
        **kwargs,
    )


def time_pretrain(model, steps: int, faults: list[float] | None = None) -> float:
    """Steps/s of ``model.pretrain(steps)``; appends the minor page faults per step to ``faults`` if given."""
    faults_before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    model.pretrain(steps, log_interval=10**9)
    elapsed = time.perf_counter() - start
    if faults is not None:
        faults.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_before) / steps)
    return steps / elapsed


def count_step_flops(qf: list[int], dataset) -> float:
    """Matmul FLOPs of one CalQL gradient step (the plain autograd path, whose matmuls FlopCounterMode sees)."""
    from torch.utils.flop_counter import FlopCounterMode

    model = make_model("CalQL", qf, "fp32", dataset)
    model.critic.fused_kernels = model.critic_target.fused_kernels = False
    model.pretrain(1)
    counter = FlopCounterMode(display=False)
    with counter:
        model.pretrain(1)
    return float(counter.get_total_flops())


# ---------------------------------------------------------------------------------------------- machine
def matmul_peak(threads: int, repeats: int = 15) -> dict[str, float]:
    """Best GFLOP/s over a few GEMM shapes (square, and the critic's own) and repeats, fp32 and bf16."""
    th.set_num_threads(threads)
    shapes = [(2048, 2048, 2048), (7936, 256, 256), (256, 7936, 256)]
    result = {}
    for dtype in (th.float32, th.bfloat16):
        best = 0.0
        for m, k, n in shapes:
            a, b = th.randn(m, k, dtype=dtype), th.randn(k, n, dtype=dtype)
            a @ b
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                a @ b
                times.append(time.perf_counter() - start)
            best = max(best, 2 * m * k * n / min(times) / 1e9)  # the peak: the fastest run seen
        result[str(dtype).replace("torch.", "")] = best
    return result


def cpu_info() -> dict[str, str]:
    info = {"platform": platform.platform(), "python": platform.python_version(), "torch": th.__version__}
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in lscpu.splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("Model name", "CPU(s)", "Thread(s) per core", "L2 cache", "L3 cache", "Flags"):
                info[key.strip()] = value.strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return info


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ---------------------------------------------------------------------------------------------- buffers, memory, loop
def buffer_sampling(n: int = 1_000_000, batch: int = 256, calls: int = 2000) -> dict[str, float]:
    """µs per sample(256) on n transitions: SB3's ReplayBuffer (online, full) and MixedReplayBuffer (offline / mixed)."""
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_road import MixedReplayBuffer, OfflineDataset

    env = DoorSizedEnv()
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n, OBS_DIM), dtype=np.float32)
    actions = rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
    rewards = rng.standard_normal(n).astype(np.float32)
    timeouts = np.arange(n) % 1000 == 999
    sb3 = ReplayBuffer(n, env.observation_space, env.action_space, device="cpu")
    sb3.observations[:, 0] = obs
    sb3.next_observations[:, 0] = obs
    sb3.actions[:, 0] = actions
    sb3.rewards[:, 0] = rewards
    sb3.timeouts[:, 0] = timeouts
    sb3.full = True
    dataset = OfflineDataset.from_arrays(obs, actions, rewards, np.zeros(n, bool), timeouts, next_observations=obs)
    mixed = MixedReplayBuffer(n, env.observation_space, env.action_space, device="cpu", dataset=dataset)
    # half of the online part filled, as during fine-tuning
    for name in ("observations", "next_observations", "actions"):
        getattr(mixed, name)[: n // 2, 0] = getattr(sb3, name)[: n // 2, 0]
    mixed.pos = n // 2

    def sample_sb3(k: int) -> None:
        for _ in range(k):
            sb3.sample(batch)

    def sample_offline_only(k: int) -> None:
        with mixed.offline_only():
            for _ in range(k):
                mixed.sample(batch)

    def sample_mixed(k: int) -> None:
        for _ in range(k):
            mixed.sample(batch)

    samplers = {
        "sb3_replay_buffer_us": sample_sb3,
        "mixed_offline_only_us": sample_offline_only,
        "mixed_half_offline_us": sample_mixed,
    }
    for sample in samplers.values():  # warm-up
        sample(50)
    # the three take turns in every round, so that a change of the machine's speed falls on all of them alike
    per_round = calls // 10
    rounds: dict[str, list[float]] = {name: [] for name in samplers}
    for _ in range(10):
        for name, sample in samplers.items():
            start = time.perf_counter()
            sample(per_round)
            rounds[name].append((time.perf_counter() - start) / per_round * 1e6)
    return {name: statistics.median(values) for name, values in rounds.items()}


MEMORY_CHILD = """
import resource, sys, numpy as np
sys.path.insert(0, {root!r})
def rss_kib(key):
    for line in open('/proc/self/status'):
        if line.startswith(key):
            return int(line.split()[1])
from sb3_road import MixedReplayBuffer, OfflineDataset
from benchmarks.profile_step import DoorSizedEnv
env = DoorSizedEnv()
base = rss_kib('VmRSS:')
dataset = OfflineDataset.from_npz({path!r})
buffer = MixedReplayBuffer(1_000_000, env.observation_space, env.action_space, device='cpu', dataset=dataset)
with buffer.offline_only():
    buffer.sample(256)
keys = ('observations', 'actions', 'rewards', 'next_observations', 'terminals', 'timeouts')
raw = sum(getattr(dataset, k).nbytes for k in keys)
print(base, rss_kib('VmHWM:'), rss_kib('VmRSS:'), raw)
"""


def dataset_memory(n: int = 1_000_000) -> dict[str, float]:
    """Peak RSS of loading an n-transition npz into a MixedReplayBuffer (fresh process), against the raw arrays."""
    import tempfile

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "door-like.npz")
        np.savez(
            path,
            observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
            actions=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
            rewards=rng.standard_normal(n).astype(np.float32),
            next_observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
            terminals=np.zeros(n, bool),
            timeouts=np.arange(n) % 1000 == 999,
        )
        out = subprocess.run(
            [sys.executable, "-c", MEMORY_CHILD.format(root=str(ROOT), path=path)],
            capture_output=True,
            text=True,
            check=True,
            cwd=str(ROOT),
        ).stdout.split()
    base, peak, final, raw = (int(x) for x in out[-4:])
    return {
        "raw_arrays_mib": raw / 2**20,
        "peak_rss_growth_mib": (peak - base) / 2**10,
        "final_rss_growth_mib": (final - base) / 2**10,
        "peak_ratio": (peak - base) * 1024 / raw,
    }


def online_overhead(env_steps: int = 2000) -> dict[str, float]:
    """
    Time per env step of CalQL.learn() outside the gradient step: policy forward, env step, MixedReplayBuffer.add
    (with its return-to-go bookkeeping), SB3's callbacks and logging. ``gradient_steps=0`` leaves train() out.
    """
    from stable_baselines3 import SAC

    calql = make_model("CalQL", [256, 256], "auto", synthetic_dataset(10_000), learning_starts=0, gradient_steps=0)
    # the same loop in plain SB3 (SAC, its ReplayBuffer, the same actor), for reference
    sac = SAC(
        "MlpPolicy", DoorSizedEnv(), learning_starts=0, gradient_steps=0, policy_kwargs=dict(net_arch=[256, 256]), device="cpu"
    )
    result = {"env_steps": env_steps}
    for name, model in (("sb3_road_calql", calql), ("sb3_sac", sac)):
        model.learn(100)
        rates = []
        for _ in range(3):
            start = time.perf_counter()
            model.learn(env_steps, reset_num_timesteps=False)
            rates.append((time.perf_counter() - start) / env_steps * 1e6)
        result[f"{name}_us_per_env_step"] = statistics.median(rates)
    result["us_per_env_step_outside_train"] = result["sb3_road_calql_us_per_env_step"]
    return result


# ---------------------------------------------------------------------------------------------- main
def run_steps(args, threads: int) -> dict:
    th.set_num_threads(threads)
    dataset = synthetic_dataset(100_000)
    workers = {} if args.skip_d3rlpy else {"d3rlpy CalQL": D3rlpyWorker(threads), D3RLPY_TUNED: D3rlpyWorker(threads, True)}
    # (algo, precision, fused): fused=False is the plain autograd critic, the code before issue 6's fast path
    variants = [(algo, precision, True) for algo in ("CalQL", "CQL") for precision in ("fp32", "bf16")]
    variants += [("CalQL", precision, False) for precision in ("fp32", "bf16")]
    if threads == 2:
        # two cores as two critic threads (torch itself at one thread): EnsembleCritic.parallel_members
        variants += [(algo, "bf16", "parallel") for algo in ("CalQL", "CQL")]
    models = {}
    for name, qf in CONFIGS.items():
        for algo, precision, fused in variants:
            model = make_model(algo, qf, precision, dataset)
            model.critic.fused_kernels = model.critic_target.fused_kernels = bool(fused)
            model.critic.parallel_members = model.critic_target.parallel_members = fused == "parallel"
            model.pretrain(3)
            models[(name, algo, precision, fused)] = model
    samples: dict[str, list[float]] = {}
    faults: dict[str, list[float]] = {}  # minor page faults per step (see sb3_road/common/allocator.py)
    loads = [load_average()]
    for round_index in range(args.rounds):
        for name, qf in CONFIGS.items():
            for label, worker in workers.items():
                samples.setdefault(f"{label} {name}", []).append(worker.steps_per_s(qf, args.d3rlpy_steps[name]))
            for algo, precision, fused in variants:
                suffix = {True: "", False: " plain-autograd", "parallel": " critics-on-2-threads"}[fused]
                key = f"sb3_road {algo} {precision}{suffix} {name}"
                if fused == "parallel":
                    th.set_num_threads(1)
                model = models[(name, algo, precision, fused)]
                samples.setdefault(key, []).append(time_pretrain(model, args.steps[name], faults.setdefault(key, [])))
                th.set_num_threads(threads)
        loads.append(load_average())
        print(f"  round {round_index + 1}/{args.rounds} done, load {loads[-1]}", flush=True)
    for worker in workers.values():
        worker.close()
    return {
        "threads": threads,
        "samples": samples,
        "median": {k: statistics.median(v) for k, v in samples.items()},
        "page_faults_per_step_median": {k: statistics.median(v) for k, v in faults.items()},
        "load": loads,
    }


def table(result: dict) -> str:
    lines = []
    for block in result["steps"]:
        threads = block["threads"]
        peak = result["matmul_peak_gflops"][str(threads)]
        lines.append(
            f"\n**{threads} thread(s)**, matmul peak measured: fp32 {peak['float32']:.0f} GFLOP/s, "
            f"bf16 {peak['bfloat16']:.0f} GFLOP/s; load average during the steps: {block['load'][0]} -> {block['load'][-1]}\n"
        )
        lines.append("| implementation | Q 256x2 steps/s | x d3rlpy | % of peak | Q 256x4 steps/s | x d3rlpy | % of peak |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- |")
        median = block["median"]
        names = sorted({key.rsplit(" ", 1)[0] for key in median}, key=lambda k: (not k.startswith("d3rlpy"), k))
        for impl in names:
            row = [impl]
            for config in CONFIGS:
                value = median.get(f"{impl} {config}")
                reference = median.get(f"d3rlpy CalQL {config}")
                if value is None:
                    row += ["-", "-", "-"]
                    continue
                gflops = result["step_gflop"][config] * value
                dtype = "bfloat16" if "bf16" in impl else "float32"
                row += [
                    f"{value:.2f}",
                    f"{value / reference:.2f}x" if reference else "-",
                    f"{100 * gflops / peak[dtype]:.0f}% ({'bf16' if dtype == 'bfloat16' else 'fp32'})",
                ]
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def render(result: dict, json_name: str) -> str:
    """The markdown of one run (the table of ``--update-readme``)."""
    flags = result["cpu"].get("Flags", "").split()
    relevant = [flag for flag in flags if flag.startswith(("avx512", "amx", "avx_vnni", "avx2", "fma"))]
    text = [
        f"Run {result['started_utc']} -> {result['finished_utc']}, `{result['command']}`, "
        f"CPU: {result['cpu'].get('Model name')} "
        f"({result['cpu'].get('CPU(s)')} CPUs), torch {result['cpu'].get('torch')}; "
        f"load average at start {result['load_at_start']}, "
        f"at end {result['load_at_end']}. One step = {result['step_gflop']['256x2']:.1f} GFLOP (Q 256x2), "
        f"{result['step_gflop']['256x4']:.1f} GFLOP (Q 256x4). Raw data: `benchmarks/results/{json_name}`.",
        f"CPU flags (lscpu; the vector and matrix ones): {' '.join(relevant)}; torch.backends.mkldnn available: "
        f"{result.get('mkldnn_available', 'not recorded')}.",
        table(result),
    ]
    if "buffer_sample" in result:
        b, m, o = result["buffer_sample"], result["dataset_memory"], result["online_loop"]
        text.append(
            f"\n| other measurement | value |\n| --- | --- |\n"
            f"| SB3 `ReplayBuffer.sample(256)`, 1M transitions | {b['sb3_replay_buffer_us']:.0f} µs |\n"
            f"| `MixedReplayBuffer.sample(256)`, offline only (pre-training), 1M offline | "
            f"{b['mixed_offline_only_us']:.0f} µs |\n"
            f"| `MixedReplayBuffer.sample(256)`, m = 0.5, 1M offline + 500k online | {b['mixed_half_offline_us']:.0f} µs |\n"
            f"| 1M-transition dataset: raw arrays | {m['raw_arrays_mib']:.0f} MiB |\n"
            f"| peak RSS growth loading it (npz -> OfflineDataset -> MixedReplayBuffer) | {m['peak_rss_growth_mib']:.0f} MiB "
            f"= {m['peak_ratio']:.2f}x raw (after: {m['final_rss_growth_mib']:.0f} MiB) |\n"
            f"| online loop outside `train()`, per env step (no-op env of door sizes, CalQL 256x2, gradient_steps=0) | "
            f"{o['sb3_road_calql_us_per_env_step']:.0f} µs (plain SB3 SAC, same loop: {o['sb3_sac_us_per_env_step']:.0f} µs) |"
        )
    return "\n".join(text)


def update_readme(text: str) -> None:
    path = HERE / "README.md"
    content = path.read_text()
    begin, end = "<!-- speed:begin -->", "<!-- speed:end -->"
    if begin not in content or end not in content:
        raise ValueError(f"{path} has no {begin} / {end} markers to write the table between.")
    head, rest = content.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{begin}\n{text}\n{end}{tail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts to measure")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the table gives medians")
    parser.add_argument("--quick", action="store_true", help="fewer steps and rounds, skip memory/loop parts")
    parser.add_argument("--skip-d3rlpy", action="store_true")
    parser.add_argument("--update-readme", action="store_true")
    parser.add_argument("--render", metavar="JSON", help="only re-render the table of an earlier results file")
    args = parser.parse_args()
    if args.render:
        path = Path(args.render)
        markdown = render(json.loads(path.read_text()), path.name)
        print(markdown)
        if args.update_readme:
            update_readme(markdown)
        return
    args.steps = {"256x2": 20, "256x4": 10}
    args.d3rlpy_steps = {"256x2": 10, "256x4": 6}
    if args.quick:
        args.rounds = min(args.rounds, 2)
        args.steps = {"256x2": 6, "256x4": 4}
        args.d3rlpy_steps = {"256x2": 4, "256x4": 3}
    started = datetime.datetime.now(datetime.timezone.utc)
    result: dict = {
        "command": "python " + " ".join(sys.argv),
        "started_utc": started.isoformat(timespec="seconds"),
        "cpu": cpu_info(),
        "load_at_start": load_average(),
        "mkldnn_available": th.backends.mkldnn.is_available(),
        "config": "CalQL/CQL, obs 39, act 28, policy 256x2, batch 256, 10 actions, Lagrange on; synthetic dataset",
    }
    dataset = synthetic_dataset(10_000)
    result["step_gflop"] = {name: count_step_flops(qf, dataset) / 1e9 for name, qf in CONFIGS.items()}
    result["matmul_peak_gflops"] = {}
    result["steps"] = []
    for threads in (int(x) for x in args.threads.split(",")):
        print(f"threads={threads}: matmul peak ...", flush=True)
        result["matmul_peak_gflops"][str(threads)] = matmul_peak(threads)
        print(f"threads={threads}: gradient steps ...", flush=True)
        result["steps"].append(run_steps(args, threads))
    th.set_num_threads(1)
    if not args.quick:
        print("buffer sampling, dataset memory, online loop ...", flush=True)
        result["buffer_sample"] = buffer_sampling()
        result["dataset_memory"] = dataset_memory()
        result["online_loop"] = online_overhead()
    result["load_at_end"] = load_average()
    result["finished_utc"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    result["peak_rss_mib_this_process"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = HERE / "results" / f"speed-{started.strftime('%Y%m%dT%H%M%SZ')}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    markdown = render(result, out.name)
    print(markdown)
    (HERE / "results" / "speed-latest.md").write_text(markdown + "\n")
    if args.update_readme:
        update_readme(markdown)


if __name__ == "__main__":
    main()
