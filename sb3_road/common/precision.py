"""
Compute precision of the critic: bf16 where the hardware runs it natively, fp32 master weights and losses; and the
CPU's handling of subnormal floats during the gradient steps.
"""

import contextlib
from collections.abc import Iterator

import torch as th

PRECISIONS = ("auto", "fp32", "bf16")


def _cpuinfo_flags() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return cpuinfo.read()
    except OSError:
        return ""


def cpu_supports_bf16() -> bool:
    """
    Whether this CPU has native bf16 matmuls: AMX (``amx_bf16``) or AVX512-BF16.

    Asks PyTorch's own CPU feature detection where it has one (any OS), else reads /proc/cpuinfo (Linux).
    """
    cpu = getattr(th, "cpu", None)
    amx = getattr(cpu, "_is_amx_tile_supported", None)
    avx512_bf16 = getattr(cpu, "_is_avx512_bf16_supported", None)
    if amx is not None and avx512_bf16 is not None:
        try:
            return bool(amx() or avx512_bf16())
        except RuntimeError:
            pass
    flags = _cpuinfo_flags()
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: th.device) -> bool:
    """
    Decide whether the critic runs in bf16.

    ``"auto"`` picks bf16 only where the hardware has it: a CPU with AMX or AVX512-BF16, or a CUDA GPU with
    bf16 support (Ampere and newer); everywhere else fp32. ``"bf16"`` forces it (slow where emulated).

    :param precision: ``"auto"``, ``"fp32"`` or ``"bf16"``
    :param device: the model's device
    :return: True for bf16
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got '{precision}'.")
    if precision == "fp32":
        return False
    if precision == "bf16":
        return True
    if device.type == "cuda":
        return bool(th.cuda.is_available() and th.cuda.is_bf16_supported())
    if device.type == "cpu":
        return cpu_supports_bf16()
    return False


# 2^-140 is subnormal in fp32 (the smallest normal number is 2^-126): multiplied by 1 it stays 2^-140, unless the
# thread flushes subnormal numbers to zero
_SUBNORMAL = 2.0**-140


def flush_denormal_enabled() -> bool:
    """Whether the calling thread flushes subnormal fp32 numbers to zero (``torch.set_flush_denormal``)."""
    return th.tensor([_SUBNORMAL], dtype=th.float32).mul(1.0).item() == 0.0


@contextlib.contextmanager
def flushing_denormals(enabled: bool = True) -> Iterator[None]:
    """
    Flush subnormal floats to zero in the calling thread within the block, then restore the thread's previous mode.

    On x86 CPUs an arithmetic operation with a subnormal operand (below 1.2e-38 in fp32) takes many times longer than
    one with normal numbers. CQL's log-sum-exp over sampled actions makes such numbers as training goes on: the
    softmax weights of the actions whose Q-values lie far below the largest are smaller than 1.2e-38, and the
    critics' backward matmuls then run at a fraction of their speed (``benchmarks/denormals.py``). Flushing them to
    zero changes no value above that range. The mode is per thread: threads started inside the block inherit it,
    threads that already exist (PyTorch's intra-op pool when it has more than one thread) keep their own.

    :param enabled: False leaves the mode as it is (the block runs unchanged)
    """
    switch = enabled and not flush_denormal_enabled() and th.set_flush_denormal(True)
    try:
        yield
    finally:
        if switch:
            th.set_flush_denormal(False)


def subnormal_count(tensor: th.Tensor) -> int:
    """:return: the number of subnormal entries of a floating-point tensor (nonzero and below its smallest normal value)"""
    magnitude = tensor.detach().abs()
    return int(((magnitude > 0) & (magnitude < th.finfo(tensor.dtype).tiny)).sum())
