"""Restricted unpickling of OpenScene / NAVSIM log pickles (untrusted input).

An OpenScene log is a pickle of a list of frame dicts. A plain :func:`pickle.load` would import and call whatever the
file names, so :class:`RestrictedUnpickler` resolves only the globals such files need: numpy array reconstruction in
its two spellings (``numpy.core.multiarray._reconstruct`` + ``numpy.ndarray`` from older numpy, protocol-5
``numpy.core.numeric._frombuffer`` from newer numpy, each also under ``numpy._core``), ``numpy.dtype`` and numpy
scalars (``numpy.core.multiarray.scalar``), plus a few builtin containers and ``_codecs.encode`` restricted to
latin-1 (how protocol-2 pickles carry bytes). Everything else fails with
:class:`UnsafePickleError` naming ``module.class`` before anything is called.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any, Final

__all__ = ["ALLOWED_GLOBALS", "PickleLoadError", "RestrictedUnpickler", "UnsafePickleError", "load_pickle",
           "loads_restricted"]


class PickleLoadError(ValueError):
    """A pickle could not be read (truncated, corrupt, or it names a forbidden global); one line naming the file."""


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside :data:`ALLOWED_GLOBALS`."""


def _numpy_globals() -> dict[tuple[str, str], Any]:
    import numpy as np

    try:  # numpy >= 2
        from numpy._core import multiarray as _ma
        from numpy._core import numeric as _num
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray as _ma  # type: ignore[no-redef]
        from numpy.core import numeric as _num  # type: ignore[no-redef]
    out: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for mod in ("numpy.core", "numpy._core"):
        out[(f"{mod}.multiarray", "_reconstruct")] = _ma._reconstruct
        out[(f"{mod}.multiarray", "scalar")] = _ma.scalar
        out[(f"{mod}.numeric", "_frombuffer")] = _num._frombuffer
    return out


def _latin1_encode(text: str, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for array bytes, restricted to latin-1."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise UnsafePickleError(f"forbidden call _codecs.encode(..., {encoding!r})")
    return text.encode("latin1", errors)


_BUILTINS: Final[dict[tuple[str, str], Any]] = {
    ("_codecs", "encode"): _latin1_encode,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "bytes"): bytes,
    ("builtins", "complex"): complex,
    ("collections", "OrderedDict"): __import__("collections").OrderedDict,
}

ALLOWED_GLOBALS: Final[frozenset[tuple[str, str]]] = frozenset(_BUILTINS) | frozenset(_numpy_globals())


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose :meth:`find_class` resolves only :data:`ALLOWED_GLOBALS` (no imports otherwise)."""

    _table: dict[tuple[str, str], Any] | None = None

    def find_class(self, module: str, name: str) -> Any:
        table = RestrictedUnpickler._table
        if table is None:
            table = RestrictedUnpickler._table = {**_BUILTINS, **_numpy_globals()}
        if module == "__builtin__":  # Python 2 spelling of protocol < 3 pickles (fix_imports)
            module = "builtins"
        obj = table.get((module, name))
        if obj is None:
            raise UnsafePickleError(f"forbidden global {module}.{name} (only numpy arrays and builtin containers "
                                    "are allowed in NAVSIM logs)")
        return obj


def loads_restricted(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler`; any failure is one :class:`PickleLoadError` line."""
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except UnsafePickleError as e:
        raise PickleLoadError(f"{source}: refused: {e}") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            MemoryError, OverflowError) as e:
        kind = "truncated" if isinstance(e, EOFError) or "truncated" in str(e) else "corrupt"
        raise PickleLoadError(f"{source}: {kind} pickle ({type(e).__name__}: {e})") from None


def load_pickle(path: str | Path) -> Any:
    """Read and restricted-unpickle one file (plain pickle, as NAVSIM writes its logs)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PickleLoadError(f"{path}: cannot read ({type(e).__name__}: {e.strerror or e})") from None
    return loads_restricted(data, str(path))
