"""Compute precision of the critic: bf16 where the hardware runs it natively, fp32 master weights and losses."""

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
