"""The machine line a benchmark prints: CPU model and the SIMD flags torch uses, cores, GPU, load."""

from __future__ import annotations

import os
import platform

_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "fma", "neon", "asimd")


def cpu_model() -> tuple[str, list[str]]:
    """The CPU's model name and which of the flags that matter for torch kernels it has (read once, by
    :mod:`robobert.policy.precision`, which decides the inference precision from the same flags)."""
    from robobert.policy.precision import cpu_flags
    from robobert.policy.precision import cpu_model as model_name

    flags = cpu_flags()
    return model_name(), [f for f in _FLAGS if f in flags]


def machine_line() -> str:
    """One line naming the machine: CPU model and flags, core count, GPU, load average (shared or not)."""
    model, flags = cpu_model()
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
        versions = f"torch {torch.__version__}"
    except ImportError:
        gpu, versions = "no torch", ""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (f"{model} ({' '.join(flags) or 'no listed SIMD flags'}), {os.cpu_count()} CPUs, {gpu}; "
            f"python {platform.python_version()} {versions}; load average {load[0]:.1f} / {load[1]:.1f} / "
            f"{load[2]:.1f} (1/5/15 min: above the CPU count the machine is shared and timings are noisy)")
