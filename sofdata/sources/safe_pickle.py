"""A restricted unpickler for the pickles BridgeData ships (``*.pkl``, object arrays in ``out.npy``).

A pickle is a program: its ``GLOBAL``/``STACK_GLOBAL``/``INST`` opcodes name a
callable, ``REDUCE``/``OBJ``/``NEWOBJ`` call it. This unpickler never imports
anything and never resolves a name by attribute path: ``find_class`` looks the
exact ``(module, name)`` pair up in a fixed table and returns a small checking
wrapper, not the library object. The table is the smallest set that numpy (1.x
``numpy.core.*`` and 2.x ``numpy._core.*`` spellings) and ``collections`` use to
pickle arrays, scalars, dtypes and ``OrderedDict`` in protocols 0-5 (measured on
the BridgeData and robomimic-style fixtures in the tests):

==========================================  =======================================================
``numpy.ndarray``                           an inert token, only accepted as ``_reconstruct``'s type
``numpy[._]core.multiarray._reconstruct``   ``(ndarray, (0,), b'b')`` only: an empty array for BUILD
``numpy.dtype``                             ``(str, bool, bool)``: a dtype spec such as ``'f8'``
``numpy[._]core.multiarray.scalar``         ``(dtype, bytes)``, not of an object dtype
``numpy[._]core.numeric._frombuffer``       ``(buffer, dtype, shape, order)`` (protocol 5), no objects
``_codecs.encode``                          ``(str, 'latin1')``: how protocols 0-2 spell ``bytes``
``collections.OrderedDict``                 ``()`` only; items come from SETITEMS
==========================================  =======================================================

Anything else (any other module or name, dotted names, ``os.system``,
``builtins.eval``, ``numpy.load``, ``PERSID``, extension codes) is refused with
one line naming the file. The state that ``BUILD`` passes to an array or dtype
goes to numpy's own ``__setstate__``, which checks it.
"""

from __future__ import annotations

import io
import pickle
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import SourceError, UnsafeInputError

_NP_RECONSTRUCT = np.zeros(1).__reduce__()[0]
_NP_SCALAR = np.float32(0).__reduce__()[0]
_NP_FROMBUFFER = np.zeros(1).__reduce_ex__(5)[0]
_DTYPE_SPEC = re.compile(r"^[<>|=]?[A-Za-z]\d{0,9}$")  # 'f8', 'V12', 'U2', 'M8', 'b1', 'O8'


class _NdarrayToken:
    """Stands for ``numpy.ndarray`` in a pickle: not callable, not a type (NEWOBJ refuses it)."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "<numpy.ndarray token>"


_NDARRAY = _NdarrayToken()


def _refuse(what: str) -> UnsafeInputError:
    return UnsafeInputError(f"refusing {what}")


def _reconstruct(subtype: Any, shape: Any = None, dtype: Any = None) -> np.ndarray:
    if subtype is not _NDARRAY or type(shape) is not tuple or shape != (0,) or dtype not in (b"b", "b"):
        raise _refuse("numpy _reconstruct with arguments numpy never writes (expected ndarray, (0,), b'b')")
    return _NP_RECONSTRUCT(np.ndarray, (0,), b"b")


def _dtype(spec: Any = None, align: Any = False, copy: Any = True) -> np.dtype:
    if type(spec) is not str or not _DTYPE_SPEC.match(spec) or type(align) is not bool or type(copy) is not bool:
        raise _refuse(f"numpy.dtype with arguments numpy never writes ({_short(spec)})")
    try:
        return np.dtype(spec, align, copy)
    except (TypeError, ValueError) as err:
        raise _refuse(f"numpy.dtype({_short(spec)}): {err}") from None


def _scalar(dtype: Any = None, data: Any = None) -> Any:
    if not isinstance(dtype, np.dtype) or dtype.hasobject or type(data) not in (bytes, str):
        raise _refuse("numpy scalar with arguments numpy never writes (expected a non-object dtype and bytes)")
    return _NP_SCALAR(dtype, data)


def _frombuffer(buf: Any = None, dtype: Any = None, shape: Any = None, order: Any = "C") -> np.ndarray:
    ok = (type(buf) in (bytes, bytearray, pickle.PickleBuffer) and isinstance(dtype, np.dtype) and not dtype.hasobject
          and type(shape) is tuple and all(type(n) is int and n >= 0 for n in shape) and order in ("C", "F"))
    if not ok:
        raise _refuse("numpy _frombuffer with arguments numpy never writes")
    return _NP_FROMBUFFER(buf, dtype, shape, order)


def _codecs_encode(obj: Any = None, encoding: Any = None, errors: Any = "strict") -> bytes:
    if type(obj) is not str or encoding not in ("latin1", "latin-1") or errors != "strict":
        raise _refuse("_codecs.encode other than (str, 'latin1'), which is how protocols 0-2 spell bytes")
    return obj.encode("latin1")


def _ordered_dict(*args: Any) -> OrderedDict:
    if args:
        raise _refuse("collections.OrderedDict with arguments (pickles pass its items by SETITEMS)")
    return OrderedDict()


_TABLE: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.multiarray", "scalar"): _scalar,
    ("numpy._core.multiarray", "scalar"): _scalar,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
    ("_codecs", "encode"): _codecs_encode,
    ("collections", "OrderedDict"): _ordered_dict,
}
ALLOWED_GLOBALS = frozenset(_TABLE)


def _short(value: Any, limit: int = 60) -> str:
    """A one-line, ASCII, bounded rendering of an untrusted value (names can hold newlines)."""
    text = ascii(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class RestrictedUnpickler(pickle.Unpickler):
    """Resolves only the exact pairs of ``ALLOWED_GLOBALS``, to checking wrappers; imports nothing."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _TABLE[(module, name)]
        except (KeyError, TypeError):  # TypeError: an unhashable module/name from a crafted STACK_GLOBAL
            raise UnsafeInputError(
                f"refusing to unpickle {_short(module)}.{_short(name)}: only numpy arrays, scalars, dtypes "
                "and builtin containers are allowed") from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafeInputError("refusing a persistent id (PERSID): not used by data pickles")


def _one_line(err: BaseException) -> str:
    text = str(err).strip()
    first = text.splitlines()[0] if text else type(err).__name__
    return first if len(first) <= 200 else first[:197] + "..."


def _load(stream: io.BufferedIOBase | io.BytesIO, origin: str) -> Any:
    try:
        return RestrictedUnpickler(stream, encoding="latin1").load()
    except UnsafeInputError as err:
        raise UnsafeInputError(f"{origin}: {_one_line(err)}") from None
    except MemoryError:
        raise SourceError(f"{origin}: not a readable pickle (it asks for more memory than there is)") from None
    except Exception as err:  # noqa: BLE001 - any failure of an untrusted pickle is one line naming the file
        raise SourceError(f"{origin}: not a readable pickle ({type(err).__name__}: {_one_line(err)})") from None


def safe_loads(data: bytes, origin: str = "<bytes>") -> Any:
    return _load(io.BytesIO(data), origin)


def safe_load(path: str | Path) -> Any:
    """Unpickle a file (a ``.pkl``, or an ``.npy`` holding a pickled object array)."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.read(6) != b"\x93NUMPY":
            f.seek(0)
            return _load(f, str(path))
        f.seek(0)
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                _shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                _shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except Exception as err:  # noqa: BLE001 - untrusted header
            raise SourceError(f"{path}: not a readable .npy file ({_one_line(err)})") from None
        if dtype.hasobject:
            return _load(f, str(path))
    try:
        return np.load(path, allow_pickle=False)
    except Exception as err:  # noqa: BLE001
        raise SourceError(f"{path}: not a readable .npy file ({_one_line(err)})") from None
