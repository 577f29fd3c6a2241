"""The ``onnxruntime`` inference backend: vision encoder, fusion and one UNet step as ONNX graphs.

Each graph is exported from the policy's own modules (``torch.onnx.export``, TorchScript tracer, opset
17) the first time it is needed, so it follows whatever vision encoder and fusion the config builds:

- ``vision_HxW[_film]``: pixels ``(N, 3, H, W)`` [+ film ``(N, d)``] -> tokens ``(N, n_tokens, D_vis)``,
  one graph per input size (N is dynamic);
- ``fusion_qLq_tN1xN2..``: tokens ``(B, To, N_cam, D_vis)`` of each camera, queries ``(B, Lq, d)``, their mask
  ``(B, Lq)`` [+ proprio ``(B, To, P)``] -> the head's condition ``(B, cond_dim)`` (B dynamic);
- ``unet_step``: noisy chunk ``(B, T, A)``, steps ``(B,)`` int64 and the 2L FiLM condition terms
  (``ConditionalUnet1D.cond_terms``, computed by torch once per plan) -> prediction ``(B, T, A)``.

A graph is re-exported when the weights it was made from change (version counters, as the bf16
copies). With a folder (``onnx_dir``; :func:`export_onnx` / ``robobert export-onnx`` write one, by
default ``CHECKPOINT/onnx``) graphs are read from it when their fingerprint (a hash of the weights, the
graph's inputs and the torch version) matches, and new exports are written into it, so the next start
skips the export. Everything runs in fp32: outputs equal eager torch to about 1e-6.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from robobert._optional import require_module
from robobert.files import atomic_write_bytes
from robobert.policy.precision import state_key

if TYPE_CHECKING:
    from robobert.policy.policy import RoboBERTPolicy

OPSET = 17


class _Vision(nn.Module):
    def __init__(self, vision: nn.Module):
        super().__init__()
        self.vision = vision

    def forward(self, pixels, film=None):
        return self.vision(pixels, film)


def _fusion_modules(policy: "RoboBERTPolicy") -> list[nn.Module]:
    """The modules whose weights the fusion graph holds: the decoder, the normaliser (proprio) and, when the
    action head is given its positions (``grounding.condition``), the grounding readout."""
    extra = [policy.grounding] if policy.config.grounding.condition != "none" else []
    return [policy.fusion, policy.normalizer, *extra]


class _Fusion(nn.Module):
    def __init__(self, policy: "RoboBERTPolicy", with_proprio: bool):
        super().__init__()
        self.policy_modules = nn.ModuleList(_fusion_modules(policy))
        self._fuse = policy.fuse_eager
        self.cameras = tuple(policy.config.cameras)
        self.with_proprio = with_proprio

    def forward(self, *args):
        n = len(self.cameras)
        tokens = dict(zip(self.cameras, args[:n]))
        proprio = args[n + 2] if self.with_proprio else None
        return self._fuse(tokens, args[n], args[n + 1], proprio)


class _UnetStep(nn.Module):
    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head

    def forward(self, x, t, *terms):
        return self.head(x, t, cond_terms=list(terms))


def _fingerprint(key: str, modules: Sequence[nn.Module], example: Sequence[torch.Tensor]) -> str:
    h = hashlib.sha1(f"{key}|torch {torch.__version__}|opset {OPSET}".encode())
    for x in example:
        h.update(f"|{tuple(x.shape[1:])}:{x.dtype}".encode())
    for module in modules:
        for name, t in module.state_dict().items():
            t = t.detach().cpu().contiguous()
            h.update(f"|{name}:{tuple(t.shape)}:{t.dtype}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


class _Graph:
    """One exported graph and its ONNX Runtime session; ``run(*tensors) -> tensor``."""

    def __init__(self, session, weights: tuple, source: str):
        self.session = session
        self.weights = weights
        self.source = source  # "exported" or "loaded"
        self.names = [i.name for i in session.get_inputs()]

    def run(self, *tensors: torch.Tensor) -> torch.Tensor:
        feeds = {n: np.ascontiguousarray(t.detach().cpu().numpy()) for n, t in zip(self.names, tensors)}
        return torch.from_numpy(self.session.run(None, feeds)[0])


class OnnxBackend:
    """ONNX Runtime (CPU execution provider, fp32) for vision, fusion and the UNet step; graphs exported
    lazily (see the module docstring). ``onnx_dir``: a folder to read graphs from and write them to."""

    name = "onnxruntime"

    def __init__(self, policy: "RoboBERTPolicy", onnx_dir: str | Path | None = None):
        self.ort = require_module("onnxruntime", "onnx", "the onnxruntime inference backend")
        require_module("onnx", "onnx", "exporting the policy to ONNX")
        self.policy = policy
        self.onnx_dir = Path(onnx_dir) if onnx_dir is not None else None
        self.graphs: dict[str, _Graph] = {}

    def describe(self) -> str:
        return f"onnxruntime {self.ort.__version__} CPU fp32 (vision, fusion, UNet step; sampler loop in torch)"

    # ------------------------------------------------------------------ graphs
    def _session(self, model: bytes):
        so = self.ort.SessionOptions()
        so.intra_op_num_threads = torch.get_num_threads()  # the same threads as the torch parts
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        return self.ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])

    def graph(self, key: str, module: nn.Module, weights_of: Sequence[nn.Module], example: Sequence[torch.Tensor],
              names: Sequence[str], dynamic: Mapping[str, Mapping[int, str]]) -> _Graph:
        """The graph ``key`` for the current weights: kept, read from ``onnx_dir``, or exported now."""
        weights = tuple(state_key(m) for m in weights_of)
        cached = self.graphs.get(key)
        if cached is not None and cached.weights == weights:
            return cached
        model, source = None, "exported"
        fingerprint = _fingerprint(key, weights_of, example) if self.onnx_dir is not None else None
        if fingerprint is not None:
            meta, path = self.onnx_dir / f"{key}.json", self.onnx_dir / f"{key}.onnx"
            with contextlib.suppress(OSError, ValueError):
                if json.loads(meta.read_text()).get("fingerprint") == fingerprint:
                    model, source = path.read_bytes(), "loaded"
        if model is None:
            model = self._export(module, example, names, dynamic)
            if fingerprint is not None:
                try:
                    self.onnx_dir.mkdir(parents=True, exist_ok=True)
                    atomic_write_bytes(self.onnx_dir / f"{key}.onnx", model)
                    atomic_write_bytes(self.onnx_dir / f"{key}.json", json.dumps(
                        {"fingerprint": fingerprint, "torch": torch.__version__, "opset": OPSET,
                         "inputs": {n: list(x.shape) for n, x in zip(names, example)}}, indent=1).encode())
                except OSError as e:  # a read-only checkpoint folder: keep the graph in memory only
                    warnings.warn(f"could not write the ONNX graph {key} to {self.onnx_dir}: {e}")
        graph = _Graph(self._session(model), weights, source)
        self.graphs[key] = graph
        return graph

    @staticmethod
    def _export(module: nn.Module, example: Sequence[torch.Tensor], names: Sequence[str],
                dynamic: Mapping[str, Mapping[int, str]]) -> bytes:
        buf = io.BytesIO()
        fastpath = torch.backends.mha.get_fastpath_enabled()
        torch.backends.mha.set_fastpath_enabled(False)  # the fused attention kernel has no ONNX form
        try:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                args = tuple(x.clone() for x in example)  # ordinary tensors, even if the caller's are inference ones
                torch.onnx.export(module.eval(), args, buf, dynamo=False, opset_version=OPSET,
                                  input_names=list(names), output_names=["out"],
                                  dynamic_axes={**dynamic, "out": {0: "batch"}}, do_constant_folding=True)
        finally:
            torch.backends.mha.set_fastpath_enabled(fastpath)
        return buf.getvalue()

    # ------------------------------------------------------------------ the three parts
    def vision(self, pixels: torch.Tensor, film: torch.Tensor | None) -> torch.Tensor:
        h, w = pixels.shape[-2:]
        example = [torch.zeros(2, *pixels.shape[1:])]
        names = ["pixels"]
        if film is not None:
            example.append(torch.zeros(2, film.shape[-1]))
            names.append("film")
        vision = self.policy.vision
        g = self.graph(f"vision_{h}x{w}" + ("_film" if film is not None else ""), _Vision(vision), [vision],
                       example, names, {n: {0: "batch"} for n in names})
        return g.run(pixels.float(), *([] if film is None else [film.float()])).to(pixels.device)

    def fuse(self, tokens: Mapping[str, torch.Tensor], queries: torch.Tensor, query_mask: torch.Tensor,
             proprio: torch.Tensor | None) -> torch.Tensor:
        policy = self.policy
        cams = list(policy.config.cameras)
        with_proprio = bool(policy.config.proprio_dim)
        inputs = [tokens[c] for c in cams] + [queries, query_mask] + ([proprio] if with_proprio else [])
        example = [torch.randn(2, *x.shape[1:]) for x in inputs[:len(cams) + 1]]
        example.append(torch.ones(2, *query_mask.shape[1:], dtype=torch.bool))
        if with_proprio:
            example.append(torch.randn(2, *proprio.shape[1:]))
        names = [f"tokens_{c}" for c in cams] + ["queries", "query_mask"] + (["proprio"] if with_proprio else [])
        key = f"fusion_q{queries.shape[1]}_t" + "x".join(str(tokens[c].shape[2]) for c in cams)
        if policy.config.grounding.condition != "none":  # how the readout is read is not in its weights
            key += f"_w{policy.config.grounding.window}"
        g = self.graph(key, _Fusion(policy, with_proprio), _fusion_modules(policy),
                       example, names, {n: {0: "batch"} for n in names})
        return g.run(*[x if x.dtype == torch.bool else x.float() for x in inputs]).to(queries.device)

    def denoiser(self, cond: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        policy = self.policy
        head = policy.head
        terms = head.cond_terms(cond)  # the condition's FiLM share, once per plan, in torch
        cfg = policy.config
        example = [torch.randn(2, cfg.horizon, cfg.action_dim), torch.zeros(2, dtype=torch.long)]
        example += [torch.randn(2, *t.shape[1:]) for t in terms]
        names = ["sample", "timestep"] + [f"cond_term_{i}" for i in range(len(terms))]
        g = self.graph("unet_step", _UnetStep(head), [head], example, names, {n: {0: "batch"} for n in names})
        terms = [t.float() for t in terms]

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return g.run(x.float(), t.long().expand(x.shape[0]), *terms).to(x.device)

        return denoise


def export_onnx(policy: "RoboBERTPolicy", folder: str | Path, camera_sizes: Mapping[str, tuple[int, int]] | None = None,
                instruction: str = "open the drawer", seed: int = 0, keep: bool = False) -> dict:
    """Export every graph one plan needs into ``folder`` and check it against eager torch.

    One plan on random frames runs through the ``onnxruntime`` backend (exporting and writing each
    graph) and through eager fp32 torch with the same noise. ``camera_sizes`` ``{cam: (H, W)}`` gives the
    frame size of cameras the config keeps at native resolution (``vision.size_for`` is None). ``keep``:
    leave the policy on the onnxruntime backend with these graphs loaded (else its backend is restored).
    Returns ``{"graphs": [...], "max_abs_diff": float, "files": [...]}``."""
    cfg = policy.config
    sizes = {}
    for cam in cfg.cameras:
        s = cfg.vision.size_for(cam)
        hw = (camera_sizes or {}).get(cam) or ((s, s) if s is not None else None)
        if hw is None:
            raise ValueError(f"camera {cam!r} runs at its native resolution: give its frame size "
                             f"(--camera-size {cam}=HxW)")
        sizes[cam] = hw
    g = torch.Generator().manual_seed(seed)
    images = {c: torch.randint(0, 256, (1, cfg.n_obs_steps, *sizes[c], 3), dtype=torch.uint8, generator=g)
              for c in cfg.cameras}
    proprio = torch.randn(1, cfg.n_obs_steps, cfg.proprio_dim, generator=g) if cfg.proprio_dim else None
    before = policy._backend
    try:
        policy.use_backend("torch")
        ref = policy.predict_chunk(images, instruction, proprio, torch.Generator().manual_seed(seed))
        policy.use_backend("onnxruntime", onnx_dir=folder)
        out = policy.predict_chunk(images, instruction, proprio, torch.Generator().manual_seed(seed))
        graphs = sorted(policy._backend.graphs)
        if keep:
            before = policy._backend
    finally:
        policy._backend = before
    folder = Path(folder)
    return {"graphs": graphs, "max_abs_diff": float((out - ref).abs().max()),
            "files": [str(folder / f"{k}.onnx") for k in graphs]}
