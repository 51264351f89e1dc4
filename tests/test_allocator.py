"""keep_freed_memory: the CPU step reuses freed memory instead of faulting it in again (issue 6)."""

import os
import subprocess
import sys

import pytest

from sb3_road.common.allocator import _glibc

needs_glibc = pytest.mark.skipif(_glibc() is None, reason="mallopt tuning exists only with glibc")

# a fresh process per setting: the setting is process-wide. Builds a CQL model (which applies the setting unless
# opted out), then counts the page faults of a loop that allocates and frees activation-sized tensors.
SCRIPT = r"""
import resource, sys
import torch as th
from sb3_road import CQL
from sb3_road.common import allocator
from tests.conftest import PointEnv, make_point_dataset

dataset = make_point_dataset(n_episodes=2)
CQL("MlpPolicy", PointEnv(), replay_buffer_kwargs=dict(dataset=dataset), policy_kwargs=dict(net_arch=[8]), device="cpu")

def work():
    tensors = [th.ones(2048, 1024) for _ in range(8)]  # 8 MB each
    return sum(float(t[0, 0]) for t in tensors)

work()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    work()
print(allocator._applied, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
"""


def _run(tuning: str) -> tuple[str, float]:
    env = {**os.environ, "SB3_ROAD_MALLOC_TUNING": tuning, "PYTHONPATH": os.getcwd()}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True).stdout
    applied, faults = out.split()[-2:]
    return applied, float(faults)


@needs_glibc
def test_building_a_cpu_model_keeps_freed_memory_mapped():
    applied_on, faults_on = _run("1")
    applied_off, faults_off = _run("0")
    assert (applied_on, applied_off) == ("True", "False")
    # 64 MB allocated and freed per loop: with the default settings glibc returns (part of) it to the kernel each
    # time and faults it in again; with the setting, the loop reuses the same pages
    assert faults_off > 200
    assert faults_on < 0.25 * faults_off


def test_opting_out_leaves_the_allocator_alone(monkeypatch):
    from sb3_road.common import allocator

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setenv("SB3_ROAD_MALLOC_TUNING", "0")
    assert allocator.keep_freed_memory() is False
    assert allocator._applied is False
