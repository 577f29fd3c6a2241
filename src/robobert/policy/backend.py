"""Inference backends: which runtime executes the parts of the policy that are frozen at inference.

Three parts of every plan are pure functions of fixed weights at inference: the vision encoder
(pixels -> tokens), the fusion (tokens + language queries -> the head's condition) and one denoising
step of the UNet. A backend runs them:

- ``torch``: eager PyTorch, with bfloat16 weight copies where the config asks for them *and* the CPU
  runs bf16 natively (:mod:`robobert.policy.precision`), fp32 elsewhere.
- ``onnxruntime``: the three parts exported to ONNX and run by ONNX Runtime's CPU kernels, fp32
  (:mod:`robobert.policy.onnx_backend`; the optional extra ``robobert[onnx]``). On an AVX2 CPU one
  step of the paper UNet ran 3.2x faster than eager torch and the ViT 1.4x (docs/policy.md, "Latency").

``auto`` picks ``torch`` on GPUs and where bf16 copies are requested and native, else ``onnxruntime``
when it is installed, else ``torch``. The BERT (cached per sentence), the language connector (once per
instruction) and the sampler loop stay in torch, and training, gradients and train mode always use the
eager modules, whatever the backend.
"""

from __future__ import annotations

import importlib.util
from typing import TYPE_CHECKING, Callable, Mapping

import torch

from robobert.policy.precision import Bfloat16Shadow, cpu_precision, native_bf16, use_cpu_bf16

if TYPE_CHECKING:
    from robobert.policy.policy import RoboBERTPolicy

BACKENDS = ("auto", "torch", "onnxruntime")
Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def onnxruntime_available() -> bool:
    """Whether ONNX Runtime (and the ``onnx`` package the exporter writes with) can be imported."""
    return importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None


def resolve_backend(name: str, policy: "RoboBERTPolicy") -> str:
    """``"torch"`` or ``"onnxruntime"`` for a requested backend (one of :data:`BACKENDS`)."""
    if name not in BACKENDS:
        raise ValueError(f"unknown inference backend {name!r}; known: {list(BACKENDS)}")
    if name != "auto":
        if name == "onnxruntime" and not onnxruntime_available():
            raise ImportError("the onnxruntime backend needs onnxruntime and onnx: pip install 'robobert[onnx]'")
        return name
    cfg = policy.config
    wants_bf16 = cfg.vision.cpu_inference_bf16 or cfg.unet.cpu_inference_bf16
    if policy.device.type != "cpu" or (wants_bf16 and native_bf16()) or not onnxruntime_available():
        return "torch"
    return "onnxruntime"


class TorchBackend:
    """Eager PyTorch; bfloat16 copies of the ViT / UNet on CPUs with native bf16 when the config asks."""

    name = "torch"

    def __init__(self, policy: "RoboBERTPolicy"):
        self.policy = policy
        self._vision_bf16: Bfloat16Shadow | None = None
        self._head_bf16: Bfloat16Shadow | None = None

    def describe(self) -> str:
        cfg = self.policy.config
        return (f"torch {torch.__version__} eager (vision {cpu_precision(cfg.vision.cpu_inference_bf16)}, "
                f"fusion fp32, UNet {cpu_precision(cfg.unet.cpu_inference_bf16)} on CPU)")

    def vision(self, pixels: torch.Tensor, film: torch.Tensor | None) -> torch.Tensor:
        """``(N, 3, H, W)`` pixels [+ ``(N, d)`` film] -> ``(N, n_tokens, D_vis)`` float32 tokens."""
        policy = self.policy
        if use_cpu_bf16(policy.config.vision.cpu_inference_bf16, pixels.device):
            if self._vision_bf16 is None:
                self._vision_bf16 = Bfloat16Shadow(policy.vision)
            film16 = None if film is None else film.to(torch.bfloat16)
            return self._vision_bf16(pixels.to(torch.bfloat16), film16).float()
        return policy.vision(pixels, film)

    def fuse(self, tokens: Mapping[str, torch.Tensor], queries: torch.Tensor, query_mask: torch.Tensor,
             proprio: torch.Tensor | None) -> torch.Tensor:
        return self.policy.fuse_eager(tokens, queries, query_mask, proprio)

    def denoiser(self, cond: torch.Tensor) -> Denoiser:
        """The UNet as ``(x (B, T, A), t (B,)) -> (B, T, A)`` for one plan with condition ``cond`` (B, C)."""
        head = self.policy.head
        terms = head.cond_terms(cond)  # the condition's FiLM share, computed once per plan
        if use_cpu_bf16(self.policy.config.unet.cpu_inference_bf16, cond.device):
            if self._head_bf16 is None:
                self._head_bf16 = Bfloat16Shadow(head)
            shadow = self._head_bf16
            terms16 = [t.to(torch.bfloat16) for t in terms]
            weights16 = shadow.tensors()  # checked once per plan, used by every step
            return lambda x, t: shadow.run(weights16, x.to(torch.bfloat16), t, cond_terms=terms16).float()
        return lambda x, t: head(x, t, cond_terms=terms)


def make_backend(name: str, policy: "RoboBERTPolicy", onnx_dir=None):
    """The backend object for a resolved name other than ``"torch"`` (the policy keeps its own
    :class:`TorchBackend`)."""
    from robobert.policy.onnx_backend import OnnxBackend

    return OnnxBackend(policy, onnx_dir)
