"""Reading arrays out of npz files from several threads at once.

numpy parses each ``.npy`` header with ``ast.literal_eval``, and CPython 3.11's AST construction is not safe
across threads ("SystemError: AST constructor recursion depth mismatch", python/cpython#106905). The
conversion reads frames from a thread pool (:func:`robobert.data.convert.write_chunks`), so every source that
takes arrays out of npz files does it through :func:`read_npz_array`, one thread at a time.
"""

from __future__ import annotations

import threading

import numpy as np

_READ_LOCK = threading.Lock()


def read_npz_array(npz: np.lib.npyio.NpzFile, key: str) -> np.ndarray:
    """``npz[key]`` (the member's header parsed and its array read) under the module's one lock."""
    with _READ_LOCK:
        return npz[key]
