"""A restricted unpickler for the pickles BridgeData ships (``*.pkl``, ``out.npy``).

Only numpy arrays, numpy scalars and dtypes, and builtin containers may be
reconstructed; a pickle asking for anything else (``os.system``, any class or
function) is refused and nothing it names is imported or called.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

from sofdata.errors import UnsafeInputError

_ALLOWED = {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"), ("numpy", "core.multiarray._reconstruct"),
    ("collections", "OrderedDict"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
    ("builtins", "slice"), ("builtins", "bytearray"), ("_codecs", "encode"),
}
_NUMPY_SCALAR_MODULES = ("numpy", "numpy.core.numeric", "numpy._core.numeric")


class RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED or (module in _NUMPY_SCALAR_MODULES and name.startswith(("float", "int", "uint", "bool", "complex", "str_", "bytes_"))):
            return super().find_class(module, name)
        if module == "numpy.dtypes" and name.endswith("DType"):
            return super().find_class(module, name)
        raise UnsafeInputError(f"refusing to unpickle {module}.{name}: only numpy arrays and builtin containers are allowed")


def safe_loads(data: bytes, origin: str = "<bytes>") -> Any:
    try:
        return RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except UnsafeInputError as err:
        raise UnsafeInputError(f"{origin}: {err}") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as err:
        raise UnsafeInputError(f"{origin}: not a readable pickle ({err})") from err


def safe_load(path: str | Path) -> Any:
    """Unpickle a file (a ``.pkl``, or an ``.npy`` holding a pickled object array)."""
    path = Path(path)
    raw = path.read_bytes()
    if raw[:6] == b"\x93NUMPY":
        import numpy as np

        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            _shape, _fortran, dtype = read_header(f)
            if dtype.hasobject:
                return safe_loads(f.read(), str(path))
        return np.load(path, allow_pickle=False)
    return safe_loads(raw, str(path))
