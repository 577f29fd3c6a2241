"""bfloat16 weight copies for fast CPU inference of the components where they pay off.

On this kind of CPU (AVX512-bf16 / AMX) the ViT runs about 3x faster and the UNet's matmul-shaped
convolutions about 1.7x faster with bfloat16 weights. Training always uses the fp32 weights; the copies
are only used without gradients on CPU, where the configuration asks for them.
"""

from __future__ import annotations

import torch
from torch import nn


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

    def _state_key(self) -> tuple:
        return tuple((t.data_ptr(), t._version) for t in self.module.state_dict().values())

    def tensors(self) -> dict[str, torch.Tensor]:
        """The bfloat16 copies, rebuilt first if any original changed (about 1 ms to check)."""
        key = self._state_key()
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


def use_cpu_bf16(enabled: bool, device: torch.device) -> bool:
    """Whether to run a component with its bfloat16 copies now: enabled, on CPU, no gradients."""
    return enabled and device.type == "cpu" and not torch.is_grad_enabled()
