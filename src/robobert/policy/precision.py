"""Inference precision on CPU: bfloat16 weight copies only where the CPU runs bfloat16 natively.

With native bf16 (x86 ``avx512_bf16`` or ``amx_bf16``, Arm ``bf16``) the ViT ran about 3x faster and
the UNet's matmul-shaped convolutions about 1.7x faster with bfloat16 weights (docs/policy.md). Without
it torch emulates bf16 and the same copies made the paper preset 2-4x *slower* (an AVX2 AMD EPYC), so
``cpu_inference_bf16`` in a config is a request: it is honoured only when :func:`native_bf16` is true,
and fp32 runs everywhere else. The flags are read once per process from ``/proc/cpuinfo``; tests simulate
another CPU by patching :func:`cpu_flags`. Training always uses the fp32 weights; the copies are only
used without gradients on CPU.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

import torch
from torch import nn

#: CPU flags meaning that bfloat16 matmuls run in hardware: AVX512-BF16 and AMX-BF16 (x86), FEAT_BF16 (Arm).
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")
#: The flags worth printing beside a CPU timing (vector width and bf16/int8 support).
REPORTED_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "avx512_vnni", "avx_vnni",
                  "neon", "asimd", "sve", "bf16")


@functools.lru_cache(maxsize=1)
def _read_cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "cpu model") and value.strip():
            model = value.strip()
        elif key in ("flags", "features") and not flags:  # the first core speaks for all of them
            flags = set(value.split())
    return model, frozenset(flags)


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where it does not exist)."""
    return _read_cpuinfo()[1]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else :func:`platform.processor`)."""
    return _read_cpuinfo()[0]


def native_bf16(flags: frozenset[str] | None = None) -> bool:
    """Whether the CPU (with ``flags``, default :func:`cpu_flags`) computes bfloat16 matmuls natively."""
    flags = cpu_flags() if flags is None else flags
    return any(f in flags for f in NATIVE_BF16_FLAGS)


def describe_cpu() -> str:
    """One line for benchmark output: model, torch's vector capability and the relevant flags."""
    flags = cpu_flags()
    shown = [f for f in REPORTED_FLAGS if f in flags]
    missing = [f for f in ("avx512_bf16", "amx_bf16") if f not in flags]
    return (f"{cpu_model()}, torch kernels {torch.backends.cpu.get_cpu_capability()}, flags "
            f"{' '.join(shown) or 'unknown'}" + (f" (no {', '.join(missing)})" if missing else "")
            + f"; native bf16: {'yes' if native_bf16() else 'no'}")


def use_cpu_bf16(enabled: bool, device: torch.device) -> bool:
    """Whether to run a component with its bfloat16 copies now: requested (``enabled``), on CPU, no
    gradients, and the CPU runs bf16 natively."""
    return enabled and device.type == "cpu" and not torch.is_grad_enabled() and native_bf16()


def cpu_precision(enabled: bool) -> str:
    """``"bf16"`` or ``"fp32"``: what CPU inference of a component with ``cpu_inference_bf16=enabled`` runs."""
    return "bf16" if enabled and native_bf16() else "fp32"


class Bfloat16Shadow:
    """bfloat16 copies of a module's parameters and buffers; ``shadow(*args, **kwargs)`` runs the module
    with them (``torch.func.functional_call``; the caller casts inputs and outputs).

    The copies are rebuilt whenever a parameter changes (new storage or an in-place update such as an
    optimizer step: tracked through tensor version counters), so they never go stale.
    """

    def __init__(self, module: nn.Module):
        self.module = module
        self._key: tuple | None = None
        self._tensors: dict[str, torch.Tensor] | None = None

    def tensors(self) -> dict[str, torch.Tensor]:
        """The bfloat16 copies, rebuilt first if any original changed (about 1 ms to check)."""
        key = state_key(self.module)
        if key != self._key:
            self._tensors = {k: v.to(torch.bfloat16) if v.is_floating_point() else v
                             for k, v in self.module.state_dict().items()}
            self._key = key
        return self._tensors

    def run(self, tensors: dict[str, torch.Tensor], *args, **kwargs):
        """Run the module with ``tensors`` (from :meth:`tensors`; check once, run many times)."""
        from torch.func import functional_call

        return functional_call(self.module, tensors, args, kwargs)

    def __call__(self, *args, **kwargs):
        return self.run(self.tensors(), *args, **kwargs)


def state_key(module: nn.Module) -> tuple:
    """Identity of a module's current weights: storage and version counter of every tensor (changes with
    new storage or any in-place update)."""
    return tuple((t.data_ptr(), t._version) for t in module.state_dict().values())
