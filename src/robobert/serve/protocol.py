"""The wire protocol between a robot and the policy server: msgpack messages with numpy arrays.

Only ``numpy`` and ``msgpack`` are imported here, so the thin robot client (``robobert.client``) can
use this module on a robot computer that has no torch.

Encoding. A message is one msgpack map sent as one binary websocket frame. A numpy array is the map
``{"__ndarray__": {"dtype": "uint8", "shape": [H, W, 3], "data": <raw C-order bytes>}}``; only the
dtypes in :data:`ALLOWED_DTYPES` travel (never ``object``), and the byte count must match the shape.

Requests (robot -> server), all with an optional integer ``id`` echoed in the reply:

=========  ==========================================================================================
``hello``  ``token`` (str, when the server has one), ``protocol`` (int, :data:`PROTOCOL_VERSION`),
           optional ``instruction`` (str) and ``control_period`` (s). Must come first.
``infer``  ``observation`` (see below), optional ``instruction``. Reply: ``chunk``.
``act``    ``observation`` of one frame, optional ``instruction``. Reply: ``action`` (one action from
           the session's server-side queue, re-planned when empty or when the instruction changes).
``reset``  optional ``instruction``: clears the session's observation history and action queue.
``ping``   Reply: ``pong`` with the server's clock.
=========  ==========================================================================================

An ``observation`` holds ``k`` consecutive frames (1 <= k <= n_obs_steps, oldest first), the frames
the robot captured since its previous request: ``images`` maps each camera name to ``(k, H, W, 3)``
(or ``(H, W, 3)`` for one frame) uint8; ``proprio`` is ``(k, P)`` (or ``(P,)``) float; ``timestamps``
is ``(k,)`` float64 seconds on the robot's clock (or one float). Replies: ``hello`` (session id and the
policy's cameras and timing, :func:`robobert.serve.session.policy_info`), ``chunk`` (``actions`` ``(n, A)``
float32 and ``timestamps`` ``(n,)`` float64: the time each action should be executed, ``obs_timestamp + i * control_period``), ``action``, ``reset``,
``pong``, and ``error`` (``code`` and ``message``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
NDARRAY_KEY = "__ndarray__"
ALLOWED_DTYPES = ("uint8", "int32", "int64", "float32", "float64", "bool")
REQUEST_TYPES = ("hello", "infer", "act", "reset", "ping")
MAX_INSTRUCTION_CHARS = 1000
MAX_TOKEN_CHARS = 1000
MAX_IMAGE_SIDE = 4096

# error codes of ``error`` replies
BAD_MESSAGE = "bad_message"        # not msgpack, not a map, wrong array encoding
BAD_REQUEST = "bad_request"        # a known message whose fields are wrong
UNAUTHORIZED = "unauthorized"      # missing or wrong token, or no hello yet
TOO_LARGE = "too_large"            # message over the server's size limit
BUSY = "busy"                      # too many sessions
INTERNAL = "internal"              # the policy failed on a valid request


class ProtocolError(ValueError):
    """A message that breaks the protocol; ``code`` is one of the error codes above."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


# ----------------------------------------------------------------------------------------------
# encoding


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in ALLOWED_DTYPES:
            raise TypeError(f"arrays of dtype {obj.dtype} cannot be sent; allowed: {ALLOWED_DTYPES}")
        arr = np.ascontiguousarray(obj)
        return {NDARRAY_KEY: {"dtype": arr.dtype.name, "shape": list(arr.shape), "data": arr.tobytes()}}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _decode_array(spec: Any) -> np.ndarray:
    if not isinstance(spec, dict) or set(spec) != {"dtype", "shape", "data"}:
        raise ProtocolError(BAD_MESSAGE, f"an {NDARRAY_KEY} needs exactly 'dtype', 'shape' and 'data'")
    dtype, shape, data = spec["dtype"], spec["shape"], spec["data"]
    if dtype not in ALLOWED_DTYPES:
        raise ProtocolError(BAD_MESSAGE, f"array dtype {dtype!r} not allowed; allowed: {list(ALLOWED_DTYPES)}")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise ProtocolError(BAD_MESSAGE, f"array shape must be a list of at most 8 non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError(BAD_MESSAGE, "array data must be raw bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if expected != len(data):
        raise ProtocolError(BAD_MESSAGE, f"array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _object_hook(obj: dict) -> Any:
    if NDARRAY_KEY in obj:
        if len(obj) != 1:
            raise ProtocolError(BAD_MESSAGE, f"a map holding {NDARRAY_KEY} must have no other key")
        return _decode_array(obj[NDARRAY_KEY])
    return obj


def encode(message: dict[str, Any]) -> bytes:
    """Pack a message (a dict of str keys; numpy arrays allowed anywhere) into msgpack bytes."""
    return msgpack.packb(message, default=_default, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview | str, max_bytes: int | None = None) -> dict[str, Any]:
    """Unpack one message; raise :class:`ProtocolError` for anything that is not a valid map.

    Arrays come back as read-only numpy views of the payload (copy before writing into them).
    """
    if isinstance(payload, str):
        raise ProtocolError(BAD_MESSAGE, "text frames are not accepted: send msgpack as a binary frame")
    size = len(payload)
    if max_bytes is not None and size > max_bytes:
        raise ProtocolError(TOO_LARGE, f"message of {size} bytes is over the limit of {max_bytes} bytes")
    limit = max(size, 1)
    try:
        obj = msgpack.unpackb(
            bytes(payload), raw=False, object_hook=_object_hook, strict_map_key=True,
            max_bin_len=limit, max_str_len=limit, max_array_len=limit, max_map_len=limit, max_ext_len=0,
        )
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, ValueError, UnicodeDecodeError, ...)
        detail = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise ProtocolError(BAD_MESSAGE, f"not a valid msgpack message ({detail})") from None
    if not isinstance(obj, dict):
        raise ProtocolError(BAD_MESSAGE, f"a message must be a map, got {type(obj).__name__}")
    return obj


def error_message(code: str, message: str, request_id: int | None = None) -> dict[str, Any]:
    """The ``error`` reply."""
    out: dict[str, Any] = {"type": "error", "code": code, "message": message}
    if request_id is not None:
        out["id"] = request_id
    return out


# ----------------------------------------------------------------------------------------------
# request validation


@dataclasses.dataclass
class Observation:
    """``k`` consecutive frames, oldest first.

    images: camera -> ``(k, H, W, 3)`` uint8; proprio: ``(k, P)`` float32 or None;
    timestamps: ``(k,)`` float64 seconds on the robot's clock, or None (the server then uses its own).
    """

    images: dict[str, np.ndarray]
    proprio: np.ndarray | None
    timestamps: np.ndarray | None

    @property
    def num_frames(self) -> int:
        return next(iter(self.images.values())).shape[0]


@dataclasses.dataclass
class Request:
    """A validated request. ``type`` is one of :data:`REQUEST_TYPES`."""

    type: str
    id: int | None = None
    token: str | None = None
    protocol: int = PROTOCOL_VERSION
    instruction: str | None = None
    control_period: float | None = None
    observation: Observation | None = None


_FIELDS = {
    "hello": {"type", "id", "token", "protocol", "instruction", "control_period"},
    "infer": {"type", "id", "instruction", "observation"},
    "act": {"type", "id", "instruction", "observation"},
    "reset": {"type", "id", "instruction"},
    "ping": {"type", "id"},
}


def _bad(message: str) -> ProtocolError:
    return ProtocolError(BAD_REQUEST, message)


def _check_instruction(value: Any) -> str:
    if not isinstance(value, str):
        raise _bad(f"'instruction' must be a string, got {type(value).__name__}")
    text = value.strip()
    if not text:
        raise _bad("'instruction' is empty")
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise _bad(f"'instruction' has {len(text)} characters, more than {MAX_INSTRUCTION_CHARS}")
    return text


def _frames(arr: Any, name: str, frame_ndim: int) -> np.ndarray:
    """Add the frame axis to a single frame; check the number of dimensions."""
    if not isinstance(arr, np.ndarray):
        raise _bad(f"{name} must be a numpy array, got {type(arr).__name__}")
    if arr.ndim == frame_ndim:
        arr = arr[None]
    if arr.ndim != frame_ndim + 1:
        raise _bad(f"{name} must have {frame_ndim} (one frame) or {frame_ndim + 1} (k frames) dimensions, "
                   f"got shape {tuple(arr.shape)}")
    if arr.shape[0] < 1:
        raise _bad(f"{name} holds no frame")
    return arr


def parse_observation(obs: Any, max_frames: int) -> Observation:
    """Check the structure, dtypes, shapes and values of an ``observation`` map (camera names and
    image sizes are checked against the policy by the session)."""
    if not isinstance(obs, dict):
        raise _bad(f"'observation' must be a map, got {type(obs).__name__}")
    unknown = set(obs) - {"images", "proprio", "timestamps"}
    if unknown:
        raise _bad(f"unknown field(s) in 'observation': {sorted(map(str, unknown))}; known: images, proprio, timestamps")
    images = obs.get("images")
    if not isinstance(images, dict) or not images:
        raise _bad("'observation.images' must be a non-empty map of camera name -> uint8 array")
    out_images: dict[str, np.ndarray] = {}
    k = None
    for cam, img in images.items():
        name = f"observation.images[{cam!r}]"
        img = _frames(img, name, 3)
        if img.dtype != np.uint8:
            raise _bad(f"{name} must be uint8 (0-255 RGB), got {img.dtype}")
        if img.shape[-1] != 3:
            raise _bad(f"{name} must be channel-last RGB (..., H, W, 3), got shape {tuple(img.shape)}")
        h, w = img.shape[1:3]
        if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
            raise _bad(f"{name} has size {h}x{w}; each side must be in 1..{MAX_IMAGE_SIDE}")
        if k is not None and img.shape[0] != k:
            raise _bad(f"cameras disagree on the number of frames: {name} has {img.shape[0]}, others {k}")
        k = img.shape[0]
        out_images[cam] = img
    assert k is not None
    if k > max_frames:
        raise _bad(f"observation holds {k} frames; at most n_obs_steps={max_frames} are used")
    proprio = obs.get("proprio")
    if proprio is not None:
        proprio = _frames(proprio, "observation.proprio", 1)
        if proprio.dtype.kind != "f":
            raise _bad(f"observation.proprio must be float32 or float64, got {proprio.dtype}")
        if proprio.shape[0] != k:
            raise _bad(f"observation.proprio has {proprio.shape[0]} frames, the images {k}")
        if not np.isfinite(proprio).all():
            raise _bad("observation.proprio contains NaN or infinite values")
        proprio = proprio.astype(np.float32)
    stamps = obs.get("timestamps")
    if stamps is not None:
        if isinstance(stamps, (int, float)) and not isinstance(stamps, bool):
            stamps = np.asarray([stamps], dtype=np.float64)
        if not isinstance(stamps, np.ndarray) or stamps.dtype.kind not in "fiu":
            raise _bad("observation.timestamps must be a number or a numeric array (seconds)")
        stamps = stamps.astype(np.float64).reshape(-1)
        if stamps.shape[0] != k:
            raise _bad(f"observation.timestamps has {stamps.shape[0]} values for {k} frames")
        if not np.isfinite(stamps).all():
            raise _bad("observation.timestamps contains NaN or infinite values")
        if k > 1 and not (np.diff(stamps) > 0).all():
            raise _bad("observation.timestamps must increase from the oldest frame to the newest")
    return Observation(out_images, proprio, stamps)


def parse_request(msg: dict[str, Any], max_frames: int) -> Request:
    """Validate a decoded message into a :class:`Request`; unknown fields and wrong types are errors."""
    kind = msg.get("type")
    if kind not in REQUEST_TYPES:
        raise _bad(f"unknown request type {kind!r}; known: {list(REQUEST_TYPES)}")
    unknown = set(msg) - _FIELDS[kind]
    if unknown:
        raise _bad(f"unknown field(s) in '{kind}': {sorted(map(str, unknown))}; known: {sorted(_FIELDS[kind])}")
    req = Request(type=kind)
    rid = msg.get("id")
    if rid is not None:
        if isinstance(rid, bool) or not isinstance(rid, int):
            raise _bad(f"'id' must be an integer, got {type(rid).__name__}")
        req.id = rid
    if "instruction" in msg and msg["instruction"] is not None:
        req.instruction = _check_instruction(msg["instruction"])
    if kind == "hello":
        token = msg.get("token")
        if token is not None and (not isinstance(token, str) or len(token) > MAX_TOKEN_CHARS):
            raise _bad("'token' must be a string")
        req.token = token
        proto = msg.get("protocol", PROTOCOL_VERSION)
        if proto != PROTOCOL_VERSION:
            raise _bad(f"protocol version {proto!r} is not supported; this server speaks {PROTOCOL_VERSION}")
        period = msg.get("control_period")
        if period is not None:
            if isinstance(period, bool) or not isinstance(period, (int, float)) or not (0 < period <= 10):
                raise _bad(f"'control_period' must be a number of seconds in (0, 10], got {period!r}")
            req.control_period = float(period)
    if kind in ("infer", "act"):
        if "observation" not in msg:
            raise _bad(f"'{kind}' needs an 'observation'")
        req.observation = parse_observation(msg["observation"], max_frames=max_frames)
        if kind == "act" and req.observation.num_frames != 1:
            raise _bad("'act' takes exactly one frame per request")
    return req
