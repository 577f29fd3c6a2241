"""Reading CALVIN's pickled ``.npy`` files without running code from them.

CALVIN keeps two files as pickles inside ``.npy``: ``lang_annotations/auto_lang_ann.npy`` (a dict of
lists, strings and float arrays) and ``scene_info.npy`` (a dict of scene name -> frame range).
``np.load(..., allow_pickle=True)`` would run whatever a crafted file asks for. :func:`load_pickled_npy`
reads the ``.npy`` header itself and unpickles the payload with an unpickler that can build only:

- the pickle protocol's own values: dicts, lists, tuples, sets, strings, bytes, numbers, bools, None;
- numpy arrays, dtypes and scalars, through the few constructors numpy's own pickles name
  (``numpy[._]core.multiarray._reconstruct`` / ``scalar``, ``numpy[._]core.numeric._frombuffer``,
  ``numpy.ndarray``, ``numpy.dtype``), and ``_codecs.encode`` (how protocol-2 pickles spell bytes).

Any other global (``os.system``, ``builtins.eval``, ``subprocess.Popen``, any class) is refused before
anything is called, with a :class:`DataError` naming the file and the refused name.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

from robobert.data.sources import DataError


def _allowed() -> dict[tuple[str, str], Any]:
    import codecs

    multiarray = np._core.multiarray if hasattr(np, "_core") else np.core.multiarray
    numeric = np._core.numeric if hasattr(np, "_core") else np.core.numeric
    table: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype,
                                         ("_codecs", "encode"): codecs.encode}
    for module in ("numpy.core", "numpy._core"):  # files written by numpy 1.x name numpy.core
        table[(f"{module}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{module}.multiarray", "scalar")] = multiarray.scalar
        if hasattr(numeric, "_frombuffer"):
            table[(f"{module}.numeric", "_frombuffer")] = numeric._frombuffer
    return table


_ALLOWED = _allowed()


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"refused global '{module}.{name}'") from None

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("refused persistent id")


def load_pickled_npy(path: str | Path) -> Any:
    """The object pickled in the ``.npy`` file ``path`` (a 0-d object array is unwrapped), built
    without executing code from the file. Raises :class:`DataError` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"missing file: {path}")
    try:
        with open(path, "rb") as f:
            version = npy_format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = npy_format.read_array_header_1_0(f)
            else:
                shape, _, dtype = npy_format.read_array_header_2_0(f)
            if not dtype.hasobject:  # a plain array: numpy reads it without pickles
                f.seek(0)
                return np.load(f, allow_pickle=False)
            payload = f.read()
    except (ValueError, OSError, EOFError) as e:
        raise DataError(f"{path}: not a readable .npy file ({type(e).__name__}: {e})") from e
    try:
        obj = _RestrictedUnpickler(io.BytesIO(payload)).load()
    except pickle.UnpicklingError as e:
        raise DataError(f"{path}: unsafe or corrupt pickle ({e}); only dicts, lists, strings, numbers and numpy "
                        "arrays are accepted (see docs/safety.md)") from e
    except Exception as e:  # truncated or malformed payloads raise many types
        raise DataError(f"{path}: corrupt pickle ({type(e).__name__}: {e})") from e
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == () and shape == ():
        obj = obj.item()
    return obj
