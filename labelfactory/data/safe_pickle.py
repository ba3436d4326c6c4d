"""Reading pickles that hold data only: a restricted unpickler for mmdetection3d info files.

``pickle.load`` calls whatever callable the file names, so a crafted ``.pkl`` runs code when it
is loaded. mmdetection3d infos hold only dicts, lists, strings, numbers and numpy arrays/scalars;
:func:`load_data_pickle` resolves exactly those globals (:data:`ALLOWED_GLOBALS`) and refuses any
other with a :class:`~labelfactory.errors.DataError` naming the class, before anything of the
file is called. Loading stays an explicit step of the one adapter that needs it
(:mod:`labelfactory.data.nuscenes_info`), cached per process by the file's identity.
"""

from __future__ import annotations

import _compat_pickle
import os
import pickle
from functools import lru_cache
from pathlib import Path

from labelfactory.errors import DataError

#: ``(module, name)`` pairs a data pickle may reference: builtin containers/scalars, and what
#: numpy 1.x / 2.x pickles of arrays, dtypes and scalars call (``_codecs.encode`` carries the
#: raw bytes of a protocol-2 pickle).
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "str", "bytes", "bytearray",
                               "int", "float", "complex", "bool", "slice")]
    + [("collections", "OrderedDict"), ("_codecs", "encode")]
    + [(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")]
    + [(m, "_frombuffer") for m in ("numpy.core.numeric", "numpy._core.numeric")]
    + [("numpy", "ndarray"), ("numpy", "dtype")]
)


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle references a global outside :data:`ALLOWED_GLOBALS`."""

    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")
        self.qualname = f"{module}.{name}"


class _DataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _compat_pickle.NAME_MAPPING:  # Python 2 names of protocol 0-2 pickles
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) not in ALLOWED_GLOBALS:
            raise RefusedGlobal(module, name)
        return super().find_class(module, name)


def load_data_pickle(path: str | Path, what: str = "pickle") -> object:
    """The object in the pickle at ``path``, built from :data:`ALLOWED_GLOBALS` only.

    Raises :class:`DataError` at ``path`` when the file is unreadable, truncated or not a
    pickle, and when it references any other class or function (named in the message; nothing
    of the file has run). Cached per process by path, size, mtime and inode.
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise DataError(f"{what} unreadable: {exc}", where=path, fix="check the path and permissions") from None
    return _load(str(path), st.st_size, st.st_mtime_ns, st.st_ino, what)


@lru_cache(maxsize=4)
def _load(path: str, size: int, mtime_ns: int, inode: int, what: str) -> object:
    try:
        with open(path, "rb") as fh:
            return _DataUnpickler(fh).load()
    except RefusedGlobal as exc:
        raise DataError(f"{what} references {exc.qualname}, which is not plain data (only builtin containers and "
                        "numpy arrays/scalars are loaded; nothing of the file was run)", where=path,
                        fix="use an info file made by mmdetection3d's converters, from a source you trust") from None
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, MemoryError) as exc:
        raise DataError(f"{what} unreadable: {exc}", where=path, fix="re-create or re-copy the .pkl") from None
