"""Runs the policy for the server: one model, one worker thread, requests of several robots batched.

Each request is an observation window ``images: camera -> (To, H, W, 3) uint8``, ``proprio (To, P)``
and an instruction. The worker takes every request waiting (up to ``max_batch``), groups those whose
image sizes agree, and runs one ``policy.predict_chunk`` per group: ``(B, To, H, W, 3)`` in,
``(B, T, A)`` raw actions out. The chunk handed back is the receding-horizon part, indices
``To-1 .. To-1+Ta-1`` (or ``To-1 .. T-1`` with ``chunk_actions="horizon"``), the first being the action
for the newest observed frame, with the gripper binarised to +-1 when configured.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import queue
import threading
import time
from typing import Any, Mapping

import numpy as np

from robobert.policy.demonstrations import resolve_camera_sizes
from robobert.serve.config import ServeConfig

log = logging.getLogger(__name__)


@dataclasses.dataclass
class _Job:
    images: dict[str, np.ndarray]
    proprio: np.ndarray | None
    instruction: str
    future: concurrent.futures.Future

    def signature(self) -> tuple:
        shapes = tuple(sorted((cam, img.shape) for cam, img in self.images.items()))
        return shapes, self.proprio is None


def expected_camera_sizes(policy: Any, given: Mapping[str, tuple[int, int]]) -> Any:
    """The image sizes robots are expected to send (:class:`robobert.policy.demonstrations.CameraSizes`): the
    policy's demonstrations' (``policy.demonstrations``) unless ``given`` says otherwise, with notes and
    mismatch warnings for the server to print."""
    unknown = sorted(set(given) - set(policy.config.cameras))
    if unknown:
        raise ValueError(f"image sizes given for camera(s) {unknown} the policy does not have "
                         f"(it has {list(policy.config.cameras)})")
    return resolve_camera_sizes(getattr(policy, "demonstrations", None), tuple(policy.config.cameras), given,
                                where="the policy", options={c: f"--image-size {c}=HxW" for c in given})


class InferenceEngine:
    """Thread-safe front of one policy. ``submit`` returns a future of the ``(n, A)`` float32 chunk.

    ``config`` is the policy's :class:`robobert.policy.PolicyConfig` (cameras, timing, post-processing);
    ``camera_sizes.sizes`` the image sizes robots are expected to send."""

    def __init__(self, policy: Any, cfg: ServeConfig | None = None):
        import torch

        self._torch = torch
        self.policy = policy
        self.cfg = cfg or ServeConfig()
        if self.cfg.threads is not None:
            torch.set_num_threads(self.cfg.threads)
        self.camera_sizes = expected_camera_sizes(policy, self.cfg.image_sizes)
        self.config = policy.config
        self.device = torch.device(self.cfg.device)
        self.policy.to(self.device)
        self.policy.eval()
        self._generator = None
        if self.cfg.seed is not None:
            self._generator = torch.Generator(device=self.device).manual_seed(self.cfg.seed)
        self._slice = self.config.executed_slice(whole_horizon=self.cfg.chunk_actions == "horizon")
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self.batches_run = 0
        self.requests_run = 0

    @property
    def chunk_length(self) -> int:
        return self._slice.stop - self._slice.start

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "InferenceEngine":
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="robobert-inference", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is not None:
            self._jobs.put(None)
            self._thread.join(timeout=30)
            self._thread = None

    # -- requests ------------------------------------------------------------------------------
    def submit(self, images: dict[str, np.ndarray], instruction: str,
               proprio: np.ndarray | None = None) -> concurrent.futures.Future:
        """Queue one window (``(To, H, W, 3)`` uint8 per camera, ``(To, P)`` proprio) for the worker."""
        if self._thread is None:
            raise RuntimeError("InferenceEngine.start() has not been called")
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put(_Job(images, proprio, instruction, fut))
        return fut

    def predict(self, images: dict[str, np.ndarray], instruction: str,
                proprio: np.ndarray | None = None) -> np.ndarray:
        """Run one window now, in the calling thread: ``(n, A)`` float32 chunk (no batching)."""
        return self._run([_Job(images, proprio, instruction, concurrent.futures.Future())])[0]

    # -- worker --------------------------------------------------------------------------------
    def _take_batch(self, first: _Job) -> list[_Job]:
        batch = [first]
        deadline = time.monotonic() + self.cfg.batch_wait_s
        while len(batch) < self.cfg.max_batch:
            timeout = deadline - time.monotonic()
            try:
                job = self._jobs.get(timeout=timeout) if timeout > 0 else self._jobs.get_nowait()
            except queue.Empty:
                break
            if job is None:  # stop request: finish this batch, then stop
                self._jobs.put(None)
                break
            batch.append(job)
        return batch

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            batch = self._take_batch(job)
            groups: dict[tuple, list[_Job]] = {}
            for j in batch:
                groups.setdefault(j.signature(), []).append(j)
            for jobs in groups.values():
                try:
                    chunks = self._run(jobs)
                except Exception as e:  # a failing forward pass answers its requests, never kills the worker
                    log.exception("policy inference failed")
                    for j in jobs:
                        j.future.set_exception(e)
                    continue
                for j, c in zip(jobs, chunks):
                    j.future.set_result(c)

    def _run(self, jobs: list[_Job]) -> list[np.ndarray]:
        torch = self._torch
        with torch.inference_mode():
            images = {
                cam: torch.from_numpy(np.stack([j.images[cam] for j in jobs])).to(self.device)
                for cam in self.config.cameras
            }
            proprio = None
            if jobs[0].proprio is not None:
                proprio = torch.from_numpy(np.stack([j.proprio for j in jobs])).to(self.device)
            out = self.policy.predict_chunk(images, [j.instruction for j in jobs], proprio=proprio,
                                            generator=self._generator)
        actions = out.detach().float().cpu().numpy()[:, self._slice]
        if self.cfg.binarize_gripper:
            actions = self.config.postprocess_chunk(actions)
        self.batches_run += 1
        self.requests_run += len(jobs)
        return [np.ascontiguousarray(a, dtype=np.float32) for a in actions]
