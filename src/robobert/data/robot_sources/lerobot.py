"""Local LeRobotDataset folders (format ``lerobot``) as a converter source.

v3 layout: ``meta/info.json`` (fps, features, path templates), ``meta/tasks.parquet`` (task text ->
``task_index``), ``meta/episodes/chunk-*/file-*.parquet`` (per episode: where its rows and its video
segments are, ``videos/<key>/from_timestamp``), ``data/chunk-*/file-*.parquet`` (many episodes per
file, one row per frame), ``videos/<key>/chunk-*/file-*.mp4`` (many episodes back to back). v2.x
(one parquet and one mp4 per episode, ``meta/tasks.jsonl``) reads through the same path templates.
Video frames are decoded with PyAV (the ``av`` package); image features stored inside the parquet
files (PNG/JPEG bytes, as the ``datasets`` Image type writes them) with Pillow.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from robobert._optional import require_module
from robobert.data.robot_sources.base import (EpisodeRef, RobotDataError, RobotEpisode, RobotSource,
                                              make_episode)


def read_video_frames(path: Path, times: np.ndarray, tolerance: float) -> np.ndarray:
    """The frames of ``path`` shown at ``times`` (seconds, increasing): ``(len(times), H, W, 3)`` uint8.

    Seeks to the key frame before ``times[0]`` and decodes forward, taking for each requested time
    the nearest decoded frame; a time farther than ``tolerance`` from every frame is an error.
    """
    av = require_module("av", "lerobot", "decoding LeRobot mp4 videos")
    if not path.is_file():
        raise RobotDataError(f"video file not found: {path}")
    n = len(times)
    out: list[np.ndarray | None] = [None] * n
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = float(stream.time_base)
            container.seek(int(max(float(times[0]) - 1.0, 0.0) / tb), stream=stream, backward=True, any_frame=False)
            i, prev = 0, None  # prev: (time, frame) of the last decoded frame before times[i]
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                cur = (frame.pts * tb, frame.to_ndarray(format="rgb24"))
                while i < n and times[i] <= cur[0]:  # times[i] lies between prev and cur: take the nearer
                    best = min((c for c in (prev, cur) if c is not None), key=lambda c: abs(c[0] - times[i]))
                    if abs(best[0] - times[i]) <= tolerance:
                        out[i] = best[1]
                    i += 1
                if i >= n:
                    break
                prev = cur
            while i < n:  # requested times after the last frame
                if prev is not None and abs(prev[0] - times[i]) <= tolerance:
                    out[i] = prev[1]
                i += 1
    except Exception as e:
        raise RobotDataError(f"{path}: video cannot be decoded ({type(e).__name__}: {e})") from None
    missing = [float(t) for t, f in zip(times, out) if f is None]
    if missing:
        raise RobotDataError(f"{path}: no frame within {tolerance:.4f} s of t={missing[0]:.4f} s "
                             f"({len(missing)} of {n} requested frames missing)")
    return np.stack(out)  # type: ignore[arg-type]


def decode_image_cell(value: Any, where: str, root: Path | None = None) -> np.ndarray:
    """One parquet image cell -> ``(H, W, 3)`` uint8: ``{"bytes": PNG/JPEG, "path": ...}`` (a path
    relative to the dataset ``root`` when the bytes are absent), raw encoded bytes, or nested lists
    (``(H, W, 3)`` or ``(3, H, W)``, uint8 or float in [0, 1])."""
    from PIL import Image

    if isinstance(value, dict):
        path = value.get("path")
        value = value.get("bytes")
        if value is None and path and root is not None:
            file = root / path
            if not file.is_file():
                raise RobotDataError(f"{where}: image file {file} not found")
            value = file.read_bytes()
    if isinstance(value, (bytes, bytearray)):
        try:
            return np.asarray(Image.open(io.BytesIO(value)).convert("RGB"))
        except Exception as e:
            raise RobotDataError(f"{where}: image bytes cannot be decoded ({e})") from None
    if value is None:
        raise RobotDataError(f"{where}: image cell is empty (images stored only as paths are not supported)")
    arr = np.asarray(value)
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = arr.transpose(1, 2, 0)
    if arr.dtype.kind == "f":
        arr = np.clip(arr * 255.0 + 0.5, 0, 255)
    return arr.astype(np.uint8)


def _read_parquet(path: Path, columns: list[str] | None = None):
    pq = require_module("pyarrow.parquet", "lerobot", "reading LeRobot parquet files")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as e:
        raise RobotDataError(f"{path}: not a readable parquet file or lacks columns {columns} "
                             f"({type(e).__name__}: {e})") from None


def _numeric(table, key: str, where: str) -> np.ndarray:
    """A numeric column (scalars or fixed-length lists) as ``(N,)`` or ``(N, D)``."""
    import pyarrow as pa

    if key not in table.column_names:
        raise RobotDataError(f"{where}: column {key!r} not found; columns: {table.column_names}")
    col = table.column(key).combine_chunks()
    if col.null_count:
        raise RobotDataError(f"{where}: column {key!r} has {col.null_count} empty cells")
    try:
        if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
            lengths = set(col.value_lengths().to_pylist()) if not pa.types.is_fixed_size_list(col.type) else None
            if lengths is not None and len(lengths) > 1:
                raise RobotDataError(f"{where}: column {key!r} has rows of different lengths {sorted(lengths)}")
            flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False))
            return flat.reshape(len(col), -1)
        return np.asarray(col.to_numpy(zero_copy_only=False))
    except RobotDataError:
        raise
    except Exception as e:
        raise RobotDataError(f"{where}: column {key!r} is not numeric ({type(e).__name__}: {e})") from None


class LeRobotSource(RobotSource):
    """Episodes of a local LeRobotDataset folder (v3, or v2.x with one file per episode)."""

    format_name = "lerobot"

    def _index(self) -> list[EpisodeRef]:
        info_path = self.path / "meta" / "info.json"
        if not info_path.is_file():
            raise RobotDataError(f"{self.path} is not a LeRobot dataset: {info_path} not found")
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as e:
            raise RobotDataError(f"{info_path} is not valid JSON: {e}") from None
        self.version = str(self.info.get("codebase_version", ""))
        if not re.match(r"v[23]\.", self.version):
            raise RobotDataError(f"{info_path}: codebase_version {self.version!r} not supported (v2.x or v3.x)")
        self.fps = float(self.info.get("fps") or 0)
        if self.fps <= 0:
            raise RobotDataError(f"{info_path}: 'fps' missing or not positive")
        self.features: dict[str, Any] = self.info.get("features") or {}
        visual = [k for k, f in self.features.items() if isinstance(f, dict) and f.get("dtype") in ("video", "image")]
        self.camera_keys = self.opts.cameras or {k: k.split(".")[-1] for k in visual}
        for key in self.camera_keys:
            if key not in visual:
                raise RobotDataError(f"{info_path}: camera key {key!r} is not a video/image feature; "
                                     f"visual features: {visual}")
        self.action_key = self.opts.action_key or "action"
        if self.action_key not in self.features:
            raise RobotDataError(f"{info_path}: action key {self.action_key!r} is not a feature; "
                                 f"features: {sorted(self.features)}")
        pk = self.opts.proprio_key
        self.proprio_key = ("observation.state" if "observation.state" in self.features else "") if pk == "auto" else pk
        if self.proprio_key and self.proprio_key not in self.features:
            raise RobotDataError(f"{info_path}: proprio key {self.proprio_key!r} is not a feature")
        self.tasks = self._read_tasks()
        self.ep_meta = self._read_episode_meta()
        if self.version.startswith("v3") and not self.ep_meta and any(
                self.features[k].get("dtype") == "video" for k in self.camera_keys):
            raise RobotDataError(f"{self.path / 'meta' / 'episodes'}: no episode metadata; it is needed to find "
                                 "each episode inside the videos")
        files = sorted((self.path / "data").glob("chunk-*/*.parquet"))
        if not files:
            raise RobotDataError(f"{self.path / 'data'}: no chunk-*/*.parquet file found")
        refs = []
        for f in files:
            where = str(f.relative_to(self.path))
            cols = ["episode_index"] + (["task_index"] if "task_index" in self.features else [])
            table = _read_parquet(f, cols)
            eps = _numeric(table, "episode_index", where).astype(np.int64).reshape(-1)
            tis = _numeric(table, "task_index", where).astype(np.int64).reshape(-1) if len(cols) > 1 else None
            for ep in np.unique(eps):
                rows = np.flatnonzero(eps == ep)
                refs.append(EpisodeRef((f, int(ep)), len(rows), self._sentence(int(ep), tis, rows, where),
                                       f"{where} episode {int(ep)}"))
        refs.sort(key=lambda r: r.locator[1])
        return refs

    def _sentence(self, ep: int, task_index: np.ndarray | None, rows: np.ndarray, where: str) -> str:
        if self.opts.task:
            return self.opts.task
        if task_index is not None:
            ti = int(task_index[rows[0]])
            if ti not in self.tasks:
                raise RobotDataError(f"{where} episode {ep}: task_index {ti} not in meta/tasks")
            return self.tasks[ti]
        tasks = (self.ep_meta.get(ep) or {}).get("tasks")
        return str(tasks[0]) if tasks else ""

    def _read_tasks(self) -> dict[int, str]:
        meta = self.path / "meta"
        if (meta / "tasks.parquet").is_file():
            table = _read_parquet(meta / "tasks.parquet")
            names = table.column_names
            text = "task" if "task" in names else next((n for n in names if n.startswith("__index_level")), None)
            if "task_index" not in names or text is None:
                raise RobotDataError(f"{meta / 'tasks.parquet'}: needs 'task_index' and the task text; has {names}")
            return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(),
                                                   table.column(text).to_pylist())}
        if (meta / "tasks.jsonl").is_file():
            out = {}
            for n, line in enumerate((meta / "tasks.jsonl").read_text().splitlines()):
                if line.strip():
                    try:
                        row = json.loads(line)
                        out[int(row["task_index"])] = str(row["task"])
                    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                        raise RobotDataError(f"{meta / 'tasks.jsonl'} line {n + 1}: {e}") from None
            return out
        if self.opts.task:
            return {}
        raise RobotDataError(f"{meta}: neither tasks.parquet nor tasks.jsonl found (or give --task)")

    def _read_episode_meta(self) -> dict[int, dict[str, Any]]:
        folder = self.path / "meta" / "episodes"
        rows: dict[int, dict[str, Any]] = {}
        for f in sorted(folder.glob("chunk-*/*.parquet")) if folder.is_dir() else []:
            for row in _read_parquet(f).to_pylist():
                rows[int(row["episode_index"])] = row
        return rows

    def _video_path(self, key: str, ep: int) -> Path:
        template = self.info.get("video_path")
        if not template:
            raise RobotDataError(f"{self.path}/meta/info.json: 'video_path' missing but {key!r} is a video")
        meta = self.ep_meta.get(ep) or {}
        chunks_size = int(self.info.get("chunks_size") or 1000)
        fields = {"video_key": key, "episode_index": ep, "episode_chunk": ep // chunks_size,
                  "chunk_index": int(meta.get(f"videos/{key}/chunk_index", 0)),
                  "file_index": int(meta.get(f"videos/{key}/file_index", 0))}
        try:
            return self.path / template.format(**fields)
        except (KeyError, IndexError, ValueError) as e:
            raise RobotDataError(f"video_path template {template!r} cannot be filled ({e})") from None

    def _load(self, ref: EpisodeRef) -> RobotEpisode:
        import pyarrow as pa

        path, ep = ref.locator
        where = ref.name
        table = _read_parquet(path)
        eps = _numeric(table, "episode_index", where).astype(np.int64).reshape(-1)
        rows = table.filter(pa.array(eps == ep))
        if "frame_index" in rows.column_names:
            rows = rows.take(np.argsort(_numeric(rows, "frame_index", where).reshape(-1), kind="stable"))
        actions = _numeric(rows, self.action_key, where)
        proprio = _numeric(rows, self.proprio_key, where) if self.proprio_key else None
        stamps = (_numeric(rows, "timestamp", where).astype(np.float64).reshape(-1)
                  if "timestamp" in rows.column_names else np.arange(rows.num_rows) / self.fps)
        meta = self.ep_meta.get(ep) or {}
        images = {}
        for key, cam in self.camera_keys.items():
            if self.features[key].get("dtype") == "video":
                offset = float(meta.get(f"videos/{key}/from_timestamp", 0.0))
                images[cam] = read_video_frames(self._video_path(key, ep), offset + stamps, tolerance=0.5 / self.fps)
            else:
                if key not in rows.column_names:
                    raise RobotDataError(f"{where}: image column {key!r} missing from the parquet file")
                images[cam] = np.stack([decode_image_cell(v, f"{where} {key}[{i}]", self.path)
                                        for i, v in enumerate(rows.column(key).to_pylist())])
        return make_episode(images, actions, proprio, ref.sentence, where, self.opts)


def is_lerobot_folder(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()
