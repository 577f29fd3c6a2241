"""RoboBERTPolicy: the public policy type that training produces, evaluation loads and serving runs.

    instruction -> BERT (cached when frozen) -> perceiver connector -> queries (B, Lq, d)
    cameras (B, To, H, W, 3) -> shared vision encoder -> tokens {cam: (B, To, N, D_vis)}
        (with ``vision.language_film`` the conv encoder is FiLM-conditioned on the queries' masked mean)
    fusion decoder + masked max-pool -> (B, To, d) [++ keypoints (B, To, n_cam*2K)]
        [++ grounding positions (B, To, n_cam*2P), grounding.condition] [++ proprio (B, To, P)]
        -> condition (B, cond_dim)
    ConditionalUnet1D + DDPM/DDIM -> normalised chunk (B, T, A) -> raw actions (B, T, A)

At run time :meth:`act` keeps the last To frames' image tokens and a queue of planned actions
(chunk indices To-1 .. To-1+Ta-1), and re-plans when the queue runs out or the instruction changes.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from robobert.policy.backend import TorchBackend, make_backend, resolve_backend
from robobert.policy.checkpoint import load_policy, save_policy
from robobert.policy.configuration import PolicyConfig
from robobert.policy.diffusion import ActionDiffusion
from robobert.policy.freezing import Freezing
from robobert.policy.fusion import FusionDecoder
from robobert.policy.grounding import GroundingHead
from robobert.policy.inputs import check_actions, check_finite, check_images, check_proprio
from robobert.policy.instruction_contrast import supervised_contrast
from robobert.policy.normalize import Normalizer
from robobert.policy.session import Frame, Session
from robobert.policy.text import InstructionEncoder, LanguageConnector
from robobert.policy.unet import ConditionalUnet1D
from robobert.policy.vision import (ImagePreprocessor, build_vision_encoder, default_freeze_blocks,
                                    default_normalization)
from robobert.task_model import GRIPPER

COMPONENTS = ("text_encoder", "connector", "vision", "fusion", "head")
_NO_DECAY = ("norm", "embed", "latents", "bias")


class RoboBERTPolicy(nn.Module):
    """The RoboBERT model and its inference API (see docs/contracts.md, "The policy").

    ``pretrained=False`` builds the BERT and the ViT from their configurations with random weights
    (no download), e.g. for ``robobert info`` or tests, and leaves ``grounding.pretrained`` unloaded.
    """

    def __init__(self, config: PolicyConfig, pretrained: bool = True, *, _vision_arch: dict | None = None,
                 _text_pretrained: bool | None = None):
        super().__init__()
        if not isinstance(config, PolicyConfig):
            raise TypeError(f"config must be a PolicyConfig (see make_preset), got {type(config).__name__}")
        self.config = config
        cfg = config
        self.text_encoder = InstructionEncoder(cfg.text, pretrained if _text_pretrained is None else _text_pretrained)
        self.connector = LanguageConnector(cfg.text, self.text_encoder.hidden_size, cfg.fusion.d_model)
        self.vision = build_vision_encoder(cfg.vision, pretrained=pretrained, arch=_vision_arch,
                                           film_dim=cfg.fusion.d_model)
        self.preprocess = ImagePreprocessor(*default_normalization(cfg.vision))
        self.fusion = FusionDecoder(cfg.fusion, self.vision.dim, cfg.cameras, cfg.n_obs_steps)
        self.grounding = (GroundingHead(self.vision.dim, cfg.cameras, len(cfg.grounding.objects),
                                        cfg.fusion.d_model if cfg.grounding.target == "named" else None,
                                        cfg.grounding.window,
                                        cfg.grounding.objects.index(GRIPPER) if GRIPPER in cfg.grounding.objects
                                        else None)
                          if cfg.grounding.objects else None)
        self.head = ConditionalUnet1D(cfg.action_dim, cfg.cond_dim, cfg.unet.down_dims, cfg.unet.kernel_size,
                                      cfg.unet.n_groups, cfg.unet.step_embed_dim)
        self.normalizer = Normalizer(cfg.action_dim, cfg.proprio_dim, cfg.normalization)
        self.diffusion = ActionDiffusion(cfg.diffusion)
        self._frozen: list[nn.Module] = []
        self._session: Session | None = None
        self._eager = TorchBackend(self)
        self._backend = self._eager  # see use_backend
        self._backends: dict[tuple[str, str | None], Any] = {}  # (name, onnx_dir) -> backend, kept for reuse
        # what the training demonstrations were (camera sizes, source); set by training, saved beside the
        # weights as demonstrations.json (robobert.policy.demonstrations); None: not known
        self.demonstrations = None
        if pretrained and cfg.grounding.pretrained:  # a checkpoint (pretrained=False) brings its own weights
            from robobert.policy.pretrained_grounding import load_pretrained_grounding

            load_pretrained_grounding(self, cfg.grounding.pretrained)
        self.freeze(Freezing())  # sets self.freezing: what is frozen now

    # ------------------------------------------------------------------ basics
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def set_action_stats(self, stats: Mapping) -> None:
        """Store normalisation statistics (``min``, ``max``, ``mean``, ``std`` of shape (A,); optional
        ``proprio_mean``/``proprio_std`` (P,)) as buffers; they are saved with the checkpoint."""
        self.normalizer.set_stats(stats)

    def action_stats(self) -> dict[str, np.ndarray]:
        return self.normalizer.stats()

    @contextlib.contextmanager
    def _inference(self):
        was_training = self.training
        if was_training:  # switching modes walks every submodule: only when needed
            self.eval()
        try:
            with torch.no_grad():
                yield
        finally:
            if was_training:
                self.train(True)

    # ------------------------------------------------------------------ encoders
    def encode_instructions(self, sentences: list[str] | str) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw BERT token features (before the connector): ``(B, L, D_text)`` float32, mask ``(B, L)`` bool.
        Cached per distinct sentence while the text encoder is frozen; differentiable when trainable."""
        return self.text_encoder(sentences)

    # ------------------------------------------------------------------ inference backend
    def use_backend(self, name: str = "auto", onnx_dir: str | Path | None = None) -> str:
        """Run inference's frozen parts (vision, fusion, UNet step) with ``name``: ``"torch"``,
        ``"onnxruntime"`` or ``"auto"`` (the fastest available: :func:`robobert.policy.backend.resolve_backend`).
        ``onnx_dir``: where the onnxruntime backend reads and writes its exported graphs. Returns the
        backend chosen; :meth:`backend_description` says what it runs. Switching back to a backend used
        before keeps its exported graphs."""
        chosen = resolve_backend(name, self)
        if chosen == "torch":
            self._backend = self._eager
        else:
            key = (chosen, None if onnx_dir is None else str(Path(onnx_dir).resolve()))
            if key not in self._backends:
                self._backends[key] = make_backend(chosen, self, onnx_dir)
            self._backend = self._backends[key]
        return chosen

    @property
    def backend(self):
        """The inference backend object (``.name``: "torch" or "onnxruntime")."""
        return self._backend

    def backend_description(self) -> str:
        """One line: the backend and the precision each part runs in (CPU inference)."""
        return self._backend.describe()

    def _runtime(self, device: torch.device):
        """The backend for a call now: the chosen one for CPU inference (eval mode, no gradients), else
        eager torch (training, gradients, GPUs)."""
        b = self._backend
        if b.name != "torch" and (device.type != "cpu" or torch.is_grad_enabled() or self.training):
            return self._eager
        return b

    def _run_vision(self, pixels: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """The vision encoder through the inference backend (eager with gradients)."""
        return self._runtime(pixels.device).vision(pixels, film)

    @property
    def language_conditioned_vision(self) -> bool:
        """True when image tokens depend on the instruction (``vision.language_film``)."""
        return bool(self.vision.conditioned)

    @staticmethod
    def film_vector(queries: torch.Tensor, query_mask: torch.Tensor) -> torch.Tensor:
        """The instruction as one vector for the vision encoder's FiLM: the masked mean of the connector's
        queries, ``(B, Lq, d), (B, Lq) -> (B, d)``."""
        w = query_mask.to(queries.dtype)[..., None]
        return (queries * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)

    def vision_film(self, queries: torch.Tensor, query_mask: torch.Tensor) -> torch.Tensor | None:
        """What :meth:`encode_images` takes as ``film``: :meth:`film_vector` ``(B, d)`` for a
        language-conditioned vision encoder, None otherwise."""
        return self.film_vector(queries, query_mask) if self.language_conditioned_vision else None

    def encode_images(self, images: Mapping[str, torch.Tensor], film: torch.Tensor | None = None
                      ) -> dict[str, torch.Tensor]:
        """``{cam: (B, To, H, W, 3)}`` validated frames -> ``{cam: (B, To, N_cam, D_vis)}`` tokens.

        Each camera is resized to its configured size; cameras whose pixels end up the same size share
        one batched pass of the vision encoder. ``film`` ``(B, d)`` (:meth:`vision_film`) is required
        exactly when the vision encoder is language-conditioned (the encoder refuses it otherwise)."""
        pixels: dict[str, torch.Tensor] = {}
        films: dict[str, torch.Tensor] = {}
        lead: dict[str, tuple[int, int]] = {}
        for cam in self.config.cameras:
            x = images[cam]
            lead[cam] = (x.shape[0], x.shape[1])
            pixels[cam] = self.preprocess(x.reshape(-1, *x.shape[2:]), self.config.vision.size_for(cam))
            if self.config.fusion.keypoints and pixels[cam].shape[-2] != pixels[cam].shape[-1]:
                raise ValueError(f"camera {cam!r} gives {tuple(x.shape[2:4])} images: fusion.keypoints needs square "
                                 f"images (set vision.image_size or vision.camera_sizes)")
            if film is not None:
                if film.shape[0] != x.shape[0]:
                    raise ValueError(f"film has {film.shape[0]} rows for a batch of {x.shape[0]}")
                films[cam] = film.to(pixels[cam].device).repeat_interleave(x.shape[1], dim=0)
        groups: dict[tuple[int, int], list[str]] = {}
        for cam, p in pixels.items():
            groups.setdefault(tuple(p.shape[-2:]), []).append(cam)
        out: dict[str, torch.Tensor] = {}
        for cams in groups.values():
            group_film = torch.cat([films[c] for c in cams], dim=0) if films else None
            tokens = self._run_vision(torch.cat([pixels[c] for c in cams], dim=0), group_film)
            for cam, t in zip(cams, tokens.split([pixels[c].shape[0] for c in cams], dim=0)):
                out[cam] = t.reshape(*lead[cam], *t.shape[1:])
        return out

    def condition(self, tokens: Mapping[str, torch.Tensor], lang_emb: torch.Tensor, lang_mask: torch.Tensor,
                  proprio: torch.Tensor | None = None) -> torch.Tensor:
        """Global condition of the action head from encoded image tokens, ``(B, cond_dim)``
        (for a language-conditioned vision encoder use :meth:`observe`, which encodes the images too)."""
        queries, query_mask = self.connector(lang_emb, lang_mask)
        return self.fuse(tokens, queries, query_mask, proprio)

    def observe(self, images: Mapping[str, torch.Tensor], lang_emb: torch.Tensor, lang_mask: torch.Tensor,
                proprio: torch.Tensor | None = None) -> torch.Tensor:
        """Validated frames ``{cam: (B, To, H, W, 3)}`` + BERT features -> the head's condition
        ``(B, cond_dim)``: connector, vision (FiLM-conditioned when configured), fusion."""
        queries, query_mask = self.connector(lang_emb, lang_mask)
        return self.fuse(self.encode_images(images, self.vision_film(queries, query_mask)), queries, query_mask,
                         proprio)

    def fuse(self, tokens: Mapping[str, torch.Tensor], queries: torch.Tensor, query_mask: torch.Tensor,
             proprio: torch.Tensor | None = None) -> torch.Tensor:
        """Fusion of connector queries ``(B, Lq, d)`` with image tokens -> condition ``(B, cond_dim)``
        (``PolicyConfig.cond_dim``: To x (d + keypoint coordinates + grounding positions + P)), through the
        inference backend."""
        return self._runtime(queries.device).fuse(tokens, queries, query_mask, proprio)

    def fuse_eager(self, tokens: Mapping[str, torch.Tensor], queries: torch.Tensor, query_mask: torch.Tensor,
                   proprio: torch.Tensor | None = None, feature_dropout: float = 0.0) -> torch.Tensor:
        """:meth:`fuse` with the eager modules (what the backends export). ``feature_dropout`` zeroes each of the
        fusion's features ``(B, To, d [+ keypoints])`` with that probability (inverted dropout, whatever the
        module's mode); the grounding positions and proprio after them are kept."""
        fused = self.fusion(queries, query_mask, tokens)
        if feature_dropout:
            fused = torch.nn.functional.dropout(fused, feature_dropout, training=True)
        if self.config.grounding.condition != "none":
            where = self.grounding.condition(tokens, self.config.grounding.condition, (queries, query_mask))
            fused = torch.cat([fused, where.to(fused.dtype)], dim=-1)
        if self.config.proprio_dim:
            fused = torch.cat([fused, self.normalizer.normalize_proprio(proprio.to(fused.device))], dim=-1)
        return fused.flatten(1)

    def _language(self, batch: Mapping[str, Any], b: int) -> tuple[torch.Tensor, torch.Tensor]:
        if batch.get("lang_emb") is not None:
            emb = batch["lang_emb"].to(self.device).float()
            if emb.ndim != 3 or emb.shape[0] != b or emb.shape[2] != self.text_encoder.hidden_size:
                raise ValueError(f"lang_emb must have shape ({b}, L, {self.text_encoder.hidden_size}), "
                                 f"got {tuple(emb.shape)}")
            check_finite(emb, "lang_emb")
            mask = batch.get("lang_mask")
            mask = torch.ones(emb.shape[:2], dtype=torch.bool) if mask is None else mask
            if tuple(mask.shape) != tuple(emb.shape[:2]):
                raise ValueError(f"lang_mask must have shape {tuple(emb.shape[:2])}, got {tuple(mask.shape)}")
            mask = mask.to(self.device).bool()
            if not mask.any(dim=1).all():
                raise ValueError("lang_mask has a row without any valid token (True = real token)")
            return emb, mask
        instructions = batch.get("instruction")
        if instructions is None or len(instructions) != b:
            raise ValueError(f"the batch needs 'instruction' (a list of {b} strings) or 'lang_emb'/'lang_mask'")
        return self.encode_instructions(list(instructions))

    # ------------------------------------------------------------------ training
    def loss(self, batch: Mapping[str, Any], grounding_weight: float = 0.0, action_loss: bool = True,
             condition_dropout: float = 0.0, diffusion_samples: int = 1, proprio_dropout: float = 0.0
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Diffusion loss of a training batch (docs/contracts.md, "The training batch"), noise or clean
        chunk as target (``DiffusionConfig.prediction``); padded action steps (``action_is_pad``) are
        left out. With ``grounding_weight`` > 0, a grounding head and ``object_labels`` in the batch, plus
        ``grounding_weight`` times the grounding loss (:mod:`robobert.policy.grounding`) on the same image
        tokens; ``action_loss=False`` leaves the action head out (a grounding-only step); ``condition_dropout``
        drops the fused features of the head's condition (:meth:`fuse_eager`'s ``feature_dropout``), so that it
        learns to act from the grounding positions beside them too (``TrainConfig.condition_dropout``);
        ``diffusion_samples`` noises each action chunk that many times against one pass of the encoders and the
        fusion (``TrainConfig.diffusion_samples``); ``proprio_dropout`` replaces each sample's proprio (all its
        frames) by the statistics' mean, 0 once standardised, with that probability, so that the head cannot act
        from the robot state alone (``TrainConfig.proprio_dropout``). Returns (scalar,
        {"loss": float, "action": float, "grounding": float} (the last two when computed))."""
        cfg = self.config
        images = check_images(batch.get("images"), cfg.cameras, cfg.n_obs_steps)
        b = next(iter(images.values())).shape[0]
        actions = check_actions(batch.get("actions"), cfg.horizon, cfg.action_dim).to(self.device)
        if actions.shape[0] != b:
            raise ValueError(f"actions have batch size {actions.shape[0]}, images {b}")
        pad = batch.get("action_is_pad")
        valid = None
        if pad is not None:
            if tuple(pad.shape) != (b, cfg.horizon):
                raise ValueError(f"action_is_pad must have shape ({b}, {cfg.horizon}), got {tuple(pad.shape)}")
            valid = ~pad.to(self.device).bool()
        proprio = check_proprio(batch.get("proprio"), cfg.proprio_dim, (b, cfg.n_obs_steps))
        if proprio_dropout and proprio is not None:
            proprio = proprio.to(self.device)
            dropped = torch.rand(b, 1, 1, device=proprio.device) < proprio_dropout
            proprio = torch.where(dropped, self.normalizer.proprio_mean.to(proprio.dtype), proprio)
        queries, query_mask, tokens = self._encode(batch, images, b)
        grounded = grounding_weight > 0 and self.grounding is not None and batch.get("object_labels") is not None
        if not (action_loss or grounded):
            raise ValueError("loss(action_loss=False) needs a grounding head, object labels and grounding_weight > 0")
        total = torch.zeros((), device=self.device)
        logs: dict[str, float] = {}
        if action_loss:
            cond = (self.fuse_eager(tokens, queries, query_mask, proprio, feature_dropout=condition_dropout)
                    if condition_dropout else self.fuse(tokens, queries, query_mask, proprio))
            target = self.normalizer.normalize(actions)
            if diffusion_samples > 1:  # the copies of a chunk sit together (ActionDiffusion.loss)
                cond = cond.repeat_interleave(diffusion_samples, dim=0)
            total = self.diffusion.loss(lambda x, t: self.head(x, t, cond), target, valid, samples=diffusion_samples)
            logs["action"] = float(total.detach())
        if grounded:
            g = self._grounding_loss(tokens, batch, images, (queries, query_mask))
            logs["grounding"] = float(g.detach())
            total = total + grounding_weight * g
        logs["loss"] = float(total.detach())
        return total, logs

    def frames_grounding_loss(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """The grounding loss alone on a batch of labelled still frames (no actions; :mod:`robobert.data.grounding_frames`):
        ``images {cam: (B, To, H, W, 3)}``, ``object_labels {cam: (B, To, K, 3)}``, ``target_object (B,)`` and
        ``instruction`` (or ``lang_emb`` / ``lang_mask``); ``translate_shift`` / ``warped`` as the augmenter
        records them. Scalar."""
        if self.grounding is None:
            raise ValueError("grounding frames need a policy with a grounding head (grounding.objects)")
        images = check_images(batch.get("images"), self.config.cameras, None)
        queries, query_mask, tokens = self._encode(batch, images, next(iter(images.values())).shape[0])
        return self._grounding_loss(tokens, batch, images, (queries, query_mask))

    def instruction_contrast_loss(self, sentences: list[str], labels: torch.Tensor, temperature: float = 0.1
                                  ) -> torch.Tensor:
        """The instruction contrast (:mod:`robobert.policy.instruction_contrast`) of ``sentences`` (N) with task ids
        ``labels`` (N,) int64 over the connector's output ``(N, Lq, d)``, flattened and masked. Scalar."""
        queries, query_mask = self.connector(*self.encode_instructions(list(sentences)))
        z = (queries * query_mask.to(queries.dtype)[..., None]).flatten(1)
        return supervised_contrast(z, labels.to(z.device), temperature)

    def _encode(self, batch: Mapping[str, Any], images: Mapping[str, torch.Tensor], b: int
                ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The batch's language through the connector, and the images' tokens conditioned on it:
        (queries, query_mask, ``{cam: (B, To, N_cam, D_vis)}``)."""
        queries, query_mask = self.connector(*self._language(batch, b))
        return queries, query_mask, self.encode_images(images, self.vision_film(queries, query_mask))

    def _grounding_loss(self, tokens: Mapping[str, torch.Tensor], batch: Mapping[str, Any],
                        images: Mapping[str, torch.Tensor], language: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """The grounding head's loss on ``tokens`` against the batch's labels (mixup, shifts and warps as
        recorded); ``language`` the connector's (queries, mask), for a head that chooses the instruction's object."""
        return self.grounding.loss(tokens, batch["object_labels"], {c: tuple(x.shape[2:4]) for c, x in images.items()},
                                   batch.get("target_object"), batch.get("mixup_lambda"), batch.get("mixup_perm"),
                                   batch.get("translate_shift"), batch.get("warped"), language)

    def set_readout_window(self, window: int) -> None:
        """Read the grounding maps within ``window`` cells of their peaks (``GroundingConfig.window``; 0: the
        whole grid) from now on, and record it in the config that :meth:`save_pretrained` writes. The loss
        does not depend on it, so a trained policy's readout can be read either way."""
        if self.grounding is None:
            raise ValueError("this policy has no grounding head (grounding.objects is empty)")
        self.config = self.config.replace(grounding=self.config.grounding.replace(window=window))
        self.grounding.window = self.config.grounding.window

    def locate_objects(self, images: Mapping[str, Any], instruction: str | list[str]) -> dict[str, torch.Tensor]:
        """Where the grounding head puts each object: ``{cam: (B, To, K + 1, 2)}`` normalised (x, y) in [0, 1]
        of the image (the last row: the instruction's object), for frames ``{cam: (B, To, H, W, 3)}``."""
        if self.grounding is None:
            raise ValueError("this policy has no grounding head (grounding.objects is empty)")
        imgs = check_images(images, self.config.cameras, None)
        b = next(iter(imgs.values())).shape[0]
        sentences = [instruction] * b if isinstance(instruction, str) else list(instruction)
        with self._inference():
            queries, query_mask = self.connector(*self.encode_instructions(sentences))
            return self.grounding.locate(self.encode_images(imgs, self.vision_film(queries, query_mask)),
                                         (queries, query_mask))

    # ------------------------------------------------------------------ inference
    def _sample(self, cond: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        shape = (cond.shape[0], self.config.horizon, self.config.action_dim)
        denoise = self._runtime(cond.device).denoiser(cond)  # FiLM condition share computed once per plan
        chunk = self.diffusion.sample(denoise, shape, cond.device, generator)
        return self.normalizer.unnormalize(chunk)

    def predict_chunk(self, images: Mapping[str, Any], instruction: str | list[str], proprio: Any = None,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """Plan one chunk: images ``{cam: (B, To, H, W, 3)}``, one instruction or B of them, proprio
        ``(B, To, P)`` -> raw actions ``(B, T, A)`` float32 on the policy's device (no gripper binarising)."""
        cfg = self.config
        imgs = check_images(images, cfg.cameras, cfg.n_obs_steps)
        b = next(iter(imgs.values())).shape[0]
        sentences = [instruction] * b if isinstance(instruction, str) else list(instruction)
        if len(sentences) != b:
            raise ValueError(f"got {len(sentences)} instructions for a batch of {b}")
        prop = check_proprio(proprio, cfg.proprio_dim, (b, cfg.n_obs_steps))
        with self._inference():
            emb, mask = self.encode_instructions(sentences)
            cond = self.observe(imgs, emb, mask, prop)
            return self._sample(cond, generator)

    def new_session(self, seed: int | None = None) -> Session:
        """A fresh rollout state; ``seed`` makes its sampling reproducible."""
        gen = None
        if seed is not None:
            gen = torch.Generator(device=self.device)
            gen.manual_seed(seed)
        return Session(self.config.n_obs_steps, gen)

    def reset(self, session: Session | None = None) -> None:
        """Clear the history and the action queue of ``session`` (default: the policy's own)."""
        if session is not None:
            session.reset()
        elif self._session is not None:
            self._session.reset()

    def _encode_frame(self, frame: Frame, session: Session) -> None:
        if frame.tokens is None:
            frame.tokens = self.encode_images({c: x[None, None] for c, x in frame.images.items()},
                                              self.vision_film(*session.queries))
            session.encoded_frames += 1

    def _plan(self, session: Session) -> None:
        cfg = self.config
        if session.queries is None:  # the connector's output depends on the instruction only
            session.queries = self.connector(*self.encode_instructions([session.instruction]))
        for frame in session.frames:
            self._encode_frame(frame, session)
        frames = list(session.frames)
        tokens = {c: torch.cat([f.tokens[c] for f in frames], dim=1) for c in cfg.cameras}
        prop = torch.stack([f.proprio for f in frames])[None] if cfg.proprio_dim else None
        chunk = self._sample(self.fuse(tokens, *session.queries, prop), session.generator)
        session.queue.extend(cfg.postprocess_chunk(chunk[0, cfg.executed_slice()].float().cpu().numpy()))
        session.plans += 1

    def act(self, obs: Mapping[str, Any], instruction: str, session: Session | None = None) -> np.ndarray:
        """One control step: ``obs = {"images": {cam: (H, W, 3) uint8}, "proprio": (P,)}`` -> raw action
        ``(A,)`` float32 numpy, gripper dimension binarised to +-1. Re-plans when the queue is empty or the
        instruction changed; a frame is encoded once, when it will be part of a planning window."""
        cfg = self.config
        if not isinstance(instruction, str) or not instruction:
            raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
        if not isinstance(obs, Mapping) or "images" not in obs:
            raise KeyError("obs must be a dict with an 'images' entry {camera: (H, W, 3) array}")
        if session is None:
            if self._session is None:
                self._session = self.new_session()
            session = self._session
        images = check_images(obs["images"], cfg.cameras, None, batched=False)
        prop = check_proprio(obs.get("proprio"), cfg.proprio_dim, ())
        frame = Frame({c: images[c].to(self.device) for c in cfg.cameras},
                      None if prop is None else prop.to(self.device))
        if instruction != session.instruction:
            session.queue.clear()
            session.instruction = instruction
            session.queries = None
            if self.language_conditioned_vision:  # tokens were computed for the old instruction
                for old in session.frames:
                    old.tokens = None
        session.push(frame)
        with self._inference():
            if not session.queue:
                self._plan(session)
            elif len(session.queue) <= cfg.n_obs_steps - 1:
                self._encode_frame(frame, session)  # it falls inside the next planning window
        return session.queue.popleft().astype(np.float32)

    # ------------------------------------------------------------------ freezing and optimisation
    def freeze(self, freezing: Freezing) -> None:
        """Freeze what ``freezing`` names (:class:`robobert.policy.freezing.Freezing`) and unfreeze the rest:
        with ``vision="leading"`` the vision encoder's leading ``freeze_blocks`` blocks (default: all but the
        last of the ViT, and of the CNN when ``grounding.pretrained`` starts it); the text encoder stays frozen (eval mode) unless ``text.trainable``; connector, fusion
        and head always train. Frozen modules stay in eval mode."""
        if not isinstance(freezing, Freezing):
            raise TypeError(f"freeze takes a Freezing (what stays frozen), got {freezing!r}; a training stage's "
                            "is in robobert.train.config.STAGE_FREEZING")
        self.requires_grad_(True)
        frozen: list[nn.Module] = []
        if not self.config.text.trainable:
            self.text_encoder.requires_grad_(False)
            frozen.append(self.text_encoder)
        n = (default_freeze_blocks(self.config.vision, self.vision.num_blocks,
                                   pretrained_cnn=self.config.grounding.pretrained is not None)
             if freezing.vision == "leading" else 0)
        self.vision.freeze_leading(n)
        self._frozen = frozen + self.vision.frozen_modules()
        self.freezing = freezing
        self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        for module in getattr(self, "_frozen", []):
            module.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def _is_encoder(self, name: str) -> bool:
        return name.startswith("text_encoder.") or (name.startswith("vision.") and self.config.vision.backbone == "clip")

    def parameter_groups(self, lr: Any = None, encoder_lr: float | None = None, weight_decay: float = 0.0
                         ) -> list[dict[str, Any]]:
        """Optimizer groups of the trainable parameters: pretrained encoders (BERT, CLIP ViT) get
        ``encoder_lr`` (default ``lr``); norms, biases, embeddings and latents get no weight decay.
        ``lr`` may also be a config object with ``lr``, ``encoder_lr``, ``weight_decay`` attributes."""
        if lr is not None and not isinstance(lr, (int, float)):
            cfg = lr
            lr, encoder_lr = float(cfg.lr), getattr(cfg, "encoder_lr", None)
            weight_decay = float(getattr(cfg, "weight_decay", 0.0))
        if lr is None:
            raise ValueError("parameter_groups needs a learning rate")
        encoder_lr = lr if encoder_lr is None else encoder_lr
        buckets: dict[tuple[bool, bool], list[nn.Parameter]] = {}
        for name, p in self.named_parameters():
            if p.requires_grad:
                no_decay = p.ndim < 2 or any(k in name for k in _NO_DECAY)
                buckets.setdefault((self._is_encoder(name), no_decay), []).append(p)
        groups = []
        for (enc, no_decay), params in sorted(buckets.items()):
            groups.append({"name": f"{'encoder' if enc else 'policy'}_{'no_decay' if no_decay else 'decay'}",
                           "params": params, "lr": encoder_lr if enc else lr,
                           "weight_decay": 0.0 if no_decay else weight_decay})
        return groups

    def parameter_counts(self) -> dict[str, dict[str, int]]:
        """``{component: {"total": n, "trainable": n}}`` under the current :attr:`freezing`."""
        out = {}
        for comp in COMPONENTS + (("grounding",) if self.grounding is not None else ()):
            params = list(getattr(self, comp).parameters())
            out[comp] = {"total": sum(p.numel() for p in params),
                         "trainable": sum(p.numel() for p in params if p.requires_grad)}
        return out

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, folder: str | Path) -> Path:
        """Write ``config.json``, ``model.safetensors`` (stats included) and ``stats.json`` to ``folder``."""
        return save_policy(self, folder)

    @classmethod
    def from_pretrained(cls, folder: str | Path, device: str | torch.device | None = None) -> "RoboBERTPolicy":
        """Load a folder written by :meth:`save_pretrained`; pickles are refused."""
        return load_policy(cls, folder, device)
