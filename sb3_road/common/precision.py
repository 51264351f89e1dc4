"""Compute precision of the critic: bf16 autocast where the hardware runs it natively."""

import torch as th


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 matmuls (AMX or AVX512-BF16), read from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            flags = cpuinfo.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: th.device) -> bool:
    """
    Decide whether the critic runs in bf16.

    :param precision: ``"auto"``, ``"fp32"`` or ``"bf16"``
    :param device: the model's device
    :return: True for bf16 autocast
    """
    if precision not in ("auto", "fp32", "bf16"):
        raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got '{precision}'.")
    if precision == "fp32":
        return False
    if device.type == "cuda":
        supported = th.cuda.is_bf16_supported()
    elif device.type == "cpu":
        supported = cpu_supports_bf16()
    else:
        supported = False
    if precision == "bf16":
        return True
    return bool(supported)
