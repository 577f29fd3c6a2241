"""FNV-1 32-bit as ``pyhash`` 0.9.3 computes it: the seed of CALVIN's initial scenes.

calvin_models builds the scene of a symbolic initial state with a NumPy generator seeded by
``pyhash.fnv1_32()(str(initial_condition.values()))``. ``pyhash`` does not build on Python >= 3.11
nor with setuptools >= 58, so :func:`install_pyhash_stand_in` registers a pure-Python module under
that name when the real one is missing. It must give the same numbers bit for bit, and pyhash is
not textbook FNV-1 in two ways:

- the running value starts from the hasher's seed, 0 by default (textbook FNV-1 starts from the
  offset basis 0x811c9dc5); each step multiplies by the FNV prime 0x01000193 modulo 2**32, then
  xors in one byte;
- a Python ``str`` is hashed as its UTF-16 code units in the machine's byte order, without a byte
  order mark (UTF-16-LE on x86-64 and ARM); characters outside the BMP become surrogate pairs, and
  a lone surrogate cannot be encoded (``UnicodeEncodeError``). ``bytes`` and other contiguous
  buffers are hashed as they are.

Several arguments chain: each continues from the value the previous one left. Reference values of
pyhash 0.9.3: ``fnv1_32()(b"test") == 3698262380``, ``fnv1_32()("test") == 3910690890``,
``fnv1_32()(b"test", b"test") == 660137056``, ``fnv1_32()(b"") == 0``.
"""

from __future__ import annotations

import importlib
import sys
import types

FNV_32_PRIME = 0x01000193
_UTF16 = "utf-16-le" if sys.byteorder == "little" else "utf-16-be"


def pyhash_bytes(data: object) -> bytes:
    """The bytes pyhash feeds to the hash for ``data``: a ``str`` as UTF-16 (native order, no BOM),
    ``bytes`` / ``bytearray`` / ``memoryview`` / any C-contiguous buffer as it is."""
    if isinstance(data, str):
        return data.encode(_UTF16)  # strict: a lone surrogate raises, as in pyhash
    if isinstance(data, (bytes, bytearray)):
        return bytes(data)
    try:
        view = memoryview(data)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"pyhash hashes str or bytes-like objects, not {type(data).__name__}") from None
    if not view.c_contiguous:
        raise ValueError("pyhash hashes contiguous buffers only")
    return view.tobytes()


def fnv1_32(*data: object, seed: int = 0) -> int:
    """FNV-1 32-bit of ``data`` (chained), starting from ``seed``: ``pyhash.fnv1_32()(*data, seed=seed)``."""
    h = int(seed) & 0xFFFFFFFF
    for item in data:
        for byte in pyhash_bytes(item):
            h = ((h * FNV_32_PRIME) & 0xFFFFFFFF) ^ byte
    return h


class Fnv1_32:
    """A hasher object like ``pyhash.fnv1_32(seed=0)``: ``hasher(*data, seed=None) -> int``."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)

    def __call__(self, *data: object, seed: int | None = None) -> int:
        return fnv1_32(*data, seed=self.seed if seed is None else seed)


STAND_IN_DOC = "robobert's pure-Python stand-in for pyhash (fnv1_32 only, equal to pyhash 0.9.3)"


def install_pyhash_stand_in() -> str:
    """Make ``import pyhash; pyhash.fnv1_32()`` work; returns which one is in use.

    Returns ``"pyhash"`` when the real package imports, ``"stand-in"`` when the stand-in is (now)
    registered in ``sys.modules``. Call it before anything imports calvin_models, which imports
    pyhash at module level.
    """
    existing = sys.modules.get("pyhash")
    if existing is not None:
        return "stand-in" if getattr(existing, "__doc__", None) == STAND_IN_DOC else "pyhash"
    try:
        importlib.import_module("pyhash")
        return "pyhash"
    except ImportError:
        pass
    shim = types.ModuleType("pyhash", STAND_IN_DOC)
    shim.fnv1_32 = Fnv1_32  # type: ignore[attr-defined]
    sys.modules["pyhash"] = shim
    return "stand-in"
