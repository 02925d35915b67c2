"""Hand-assembled hostile pickles (and .npy files holding them), for the restricted unpickler's tests.

Each entry's payload, if it ran, would leave a file whose name starts with ``<marker_dir>/<index>``.
``potent`` entries are ones that plain ``pickle.loads`` (or ``np.load(allow_pickle=True)``) really
executes: a test proves that in a subprocess, so the corpus is not a list of duds.
"""

from __future__ import annotations

import io
import os
import pickle
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MARK, TUPLE, REDUCE, STOP, BUILD = b"(", b"t", b"R", b".", b"b"
P2, P4, P5 = b"\x80\x02", b"\x80\x04", b"\x80\x05"


@dataclass(frozen=True)
class Entry:
    name: str
    data: bytes
    potent: bool
    suffix: str = ".pkl"


def u(s: str) -> bytes:
    """A str pushed with SHORT_BINUNICODE / BINUNICODE (protocol >= 1 binary opcodes)."""
    b = s.encode("utf-8")
    return b"\x8c" + bytes([len(b)]) + b if len(b) < 256 else b"X" + struct.pack("<I", len(b)) + b


def by(b: bytes) -> bytes:
    """bytes pushed with SHORT_BINBYTES / BINBYTES (protocol 3)."""
    return b"C" + bytes([len(b)]) + b if len(b) < 256 else b"B" + struct.pack("<I", len(b)) + b


def i(n: int) -> bytes:
    return b"J" + struct.pack("<i", n)


def glob0(mod: str, name: str) -> bytes:  # GLOBAL: text "module\nname\n"
    return b"c" + mod.encode() + b"\n" + name.encode() + b"\n"


def sglob(mod: str, name: str) -> bytes:  # STACK_GLOBAL (protocol 4)
    return u(mod) + u(name) + b"\x93"


def call(f: bytes, *args: bytes) -> bytes:
    return f + MARK + b"".join(args) + TUPLE + REDUCE


def lst(*items: bytes) -> bytes:
    return b"]" + MARK + b"".join(items) + b"e"


def npy(payload: bytes) -> bytes:
    """An .npy file of object dtype whose body is ``payload`` (what np.save writes for object arrays)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": (1,)})
    return buf.getvalue() + payload


class _System:
    def __init__(self, cmd: str) -> None:
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def corpus(marker_dir: Path) -> list[Entry]:
    out: list[Entry] = []

    def add(name: str, data: bytes, potent: bool, suffix: str = ".pkl") -> None:
        out.append(Entry(name, data, potent, suffix))

    def m() -> str:  # this entry's marker path
        return str(marker_dir / str(len(out)))

    def code() -> str:
        return f"open({m()!r}, 'w').close()"

    def sh() -> str:
        return f"touch {m()}"

    # -- the classics, plain pickle.dumps of an os.system reduce in every protocol
    for p in range(6):
        add(f"pickle.dumps(os.system reduce), protocol {p}", pickle.dumps(_System(sh()), protocol=p), True)
    add("GLOBAL os.system, protocol 0 text", b"cos\nsystem\n(V" + sh().encode() + b"\ntR.", True)
    add("STACK_GLOBAL posix.system", P4 + call(sglob("posix", "system"), u(sh())) + STOP, True)
    add("builtins.eval", P2 + call(glob0("builtins", "eval"), u(code())) + STOP, True)
    add("builtins.exec via STACK_GLOBAL", P4 + call(sglob("builtins", "exec"), u(code())) + STOP, True)
    add("__builtin__.eval (Python 2 spelling, fix_imports)", P2 + call(glob0("__builtin__", "eval"), u(code())) + STOP,
        True)
    add("builtins.getattr(builtins.__import__('os'), 'system')(cmd)",
        P2 + call(call(glob0("builtins", "getattr"), call(glob0("builtins", "__import__"), u("os")), u("system")),
                  u(sh())) + STOP, True)
    add("operator.attrgetter('system')(importlib.import_module('os'))(cmd)",
        P2 + call(call(call(glob0("operator", "attrgetter"), u("system")),
                       call(glob0("importlib", "import_module"), u("os"))), u(sh())) + STOP, True)
    add("functools.partial(os.system, cmd)()",
        P2 + call(call(glob0("functools", "partial"), glob0("os", "system"), u(sh()))) + STOP, True)
    add("subprocess.check_call(['touch', marker])",
        P2 + call(glob0("subprocess", "check_call"), lst(u("touch"), u(m()))) + STOP, True)
    add("pickle.loads(inner os.system pickle)",
        P4 + call(sglob("pickle", "loads"), by(pickle.dumps(_System(f"touch {m()}"), protocol=2))) + STOP, True)
    add("codecs.open(marker, 'w')", P2 + call(glob0("codecs", "open"), u(m()), u("w")) + STOP, True)
    add("copyreg._reconstructor(object, object, None)",
        P2 + call(glob0("copyreg", "_reconstructor"), glob0("builtins", "object"), glob0("builtins", "object"),
                  b"N") + STOP, False)
    add("builtins.getattr alone", P2 + call(glob0("builtins", "getattr"), i(1), u("real")) + STOP, False)
    add("sys.modules", P4 + sglob("sys", "modules") + STOP, False)

    # -- dotted names: attribute paths from an allowed-looking module or name (the reported hole)
    chain = "intersect1d._implementation.__builtins__.get"
    add("dotted GLOBAL numpy." + chain + " -> eval (protocol 4)",
        P4 + call(call(glob0("numpy", chain), u("eval")), u(code())) + STOP, True)
    add("dotted STACK_GLOBAL numpy." + chain + " -> eval",
        P4 + call(call(sglob("numpy", chain), u("eval")), u(code())) + STOP, True)
    add("dotted GLOBAL numpy." + chain + " -> eval (protocol 2)",
        P2 + call(call(glob0("numpy", chain), u("eval")), u(code())) + STOP, False)
    add("dotted STACK_GLOBAL collections.namedtuple.__builtins__.get -> exec",
        P4 + call(call(sglob("collections", "namedtuple.__builtins__.get"), u("exec")), u(code())) + STOP, True)
    add("dotted STACK_GLOBAL numpy.int8.__class__ (allowed-looking prefix 'int')",
        P4 + sglob("numpy", "int8.__class__") + STOP, False)
    add("dotted STACK_GLOBAL numpy.float_power.__call__ (prefix 'float')",
        P4 + call(sglob("numpy", "float_power.__call__"), i(2), i(3)) + STOP, False)
    add("dotted numpy.core.multiarray._reconstruct (old allow-list entry)",
        P4 + sglob("numpy", "core.multiarray._reconstruct") + STOP, False)
    add("dotted past an allowed name: numpy._core.multiarray._reconstruct.__self__",
        P4 + sglob("numpy._core.multiarray", "_reconstruct.__self__") + STOP, False)
    add("dotted past an allowed name: numpy.dtype.__init_subclass__",
        P4 + sglob("numpy", "dtype.__init_subclass__") + STOP, False)
    add("dotted STACK_GLOBAL numpy.__builtins__ (module attribute)", P4 + sglob("numpy", "__builtins__") + STOP, False)
    add("dotted name through a numpy submodule's import: numpy.testing._private.utils / os.system",
        P4 + call(sglob("numpy.testing._private.utils", "os.system"), u(sh())) + STOP, True)

    # -- numpy submodules and callables that are not array reconstruction
    add("numpy.testing._private.utils.runstring(code, {})",
        P2 + call(glob0("numpy.testing._private.utils", "runstring"), u(code()), b"}") + STOP, True)
    add("numpy.save(marker, 0)", P2 + call(glob0("numpy", "save"), u(m()), i(0)) + STOP, True)
    add("numpy.savetxt(marker, [1])", P2 + call(glob0("numpy", "savetxt"), u(m()), lst(i(1))) + STOP, True)
    add("numpy.memmap(marker, 'uint8', 'w+', 0, (1,)) by REDUCE",
        P2 + call(glob0("numpy", "memmap"), u(m()), u("uint8"), u("w+"), i(0), MARK + i(1) + TUPLE) + STOP, True)
    add("numpy.fromfile('/etc/hostname') (reads a file)", P2 + call(glob0("numpy", "fromfile"), u("/etc/hostname"))
        + STOP, False)
    add("numpy.ctypeslib.load_library", P2 + call(glob0("numpy.ctypeslib", "load_library"), u("libc"), u("/lib"))
        + STOP, False)
    add("numpy.frompyfunc", P2 + call(glob0("numpy", "frompyfunc"), glob0("builtins", "eval"), i(1), i(1)) + STOP,
        False)
    add("numpy.int_ (old prefix rule 'int')", P2 + call(glob0("numpy", "int_"), i(3)) + STOP, False)
    add("numpy._core.numeric.float_ style name (old prefix rule)", P2 + glob0("numpy._core.numeric", "float64")
        + STOP, False)
    add("numpy.dtypes.Float64DType (old suffix rule)", P2 + call(glob0("numpy.dtypes", "Float64DType")) + STOP,
        False)
    add("numpy._core.multiarray._reconstruct(ndarray, (2**40,), b'b') memory bomb",
        P2 + call(glob0("numpy._core.multiarray", "_reconstruct"), glob0("numpy", "ndarray"),
                  MARK + b"\x8a\x06" + (1 << 40).to_bytes(6, "little") + TUPLE, by(b"b")) + STOP, False)
    add("numpy._core.multiarray._reconstruct with numpy.memmap as type",
        P2 + call(glob0("numpy._core.multiarray", "_reconstruct"), glob0("numpy", "memmap"),
                  MARK + i(0) + TUPLE, by(b"b")) + STOP, False)
    dtype_o = call(glob0("numpy", "dtype"), u("O8"), b"\x89", b"\x88")
    add("numpy scalar(dtype('O'), object) (object scalar)",
        P2 + call(glob0("numpy._core.multiarray", "scalar"), dtype_o, lst(i(1))) + STOP, False)
    add("numpy _frombuffer with an object dtype",
        P5 + call(glob0("numpy._core.numeric", "_frombuffer"), by(b"\0" * 8), dtype_o, MARK + i(1) + TUPLE, u("C"))
        + STOP, False)
    add("numpy.dtype('f8, i4; whatever') (spec numpy never writes)",
        P2 + call(glob0("numpy", "dtype"), u("f8,i4"), b"\x89", b"\x88") + STOP, False)

    # -- _codecs.encode abuse
    add("_codecs.encode(str, 'rot13')", P2 + call(glob0("_codecs", "encode"), u("x"), u("rot13")) + STOP, False)
    add("_codecs.encode(bytes, 'zlib_codec')", P4 + call(sglob("_codecs", "encode"), by(b"x" * 100), u("zlib_codec"))
        + STOP, False)
    add("_codecs.encode(str, 'latin1', 'backslashreplace')",
        P2 + call(glob0("_codecs", "encode"), u("x"), u("latin1"), u("backslashreplace")) + STOP, False)
    add("_codecs.encode of a non-str", P2 + call(glob0("_codecs", "encode"), lst(i(1)), u("latin1")) + STOP, False)
    add("_codecs.lookup", P2 + call(glob0("_codecs", "lookup"), u("utf-8")) + STOP, False)
    add("_codecs.encode(...) as _reconstruct's dtype argument",
        P2 + call(glob0("numpy._core.multiarray", "_reconstruct"), glob0("numpy", "ndarray"), MARK + i(0) + TUPLE,
                  call(glob0("_codecs", "encode"), u("c"), u("latin1"))) + STOP, False)

    # -- nested reduces: a forbidden call inside an allowed one
    add("OrderedDict(os.system(cmd))", P2 + call(glob0("collections", "OrderedDict"),
                                                 call(glob0("os", "system"), u(sh()))) + STOP, True)
    add("numpy scalar(dtype('f8'), builtins.eval(code))",
        P2 + call(glob0("numpy._core.multiarray", "scalar"), call(glob0("numpy", "dtype"), u("f8"), b"\x89", b"\x88"),
                  call(glob0("builtins", "eval"), u(code()))) + STOP, True)
    add("numpy.dtype(builtins.eval(code))", P2 + call(glob0("numpy", "dtype"), call(glob0("builtins", "eval"),
                                                                                      u(code()))) + STOP, True)
    empty = call(glob0("numpy._core.multiarray", "_reconstruct"), glob0("numpy", "ndarray"), MARK + i(0) + TUPLE,
                 by(b"b"))
    add("ndarray BUILD state holding builtins.eval(code)",
        P2 + empty + MARK + call(glob0("builtins", "eval"), u(code())) + TUPLE + BUILD + STOP, True)
    add("OrderedDict nested 200 deep with arguments",
        P2 + b"".join([glob0("collections", "OrderedDict") + MARK] * 200) + b"N" + (TUPLE + REDUCE) * 200 + STOP,
        False)

    # -- INST / OBJ / NEWOBJ / NEWOBJ_EX
    add("INST os system", b"(V" + sh().encode() + b"\nios\nsystem\n.", True)
    add("INST builtins eval", b"(V" + code().encode() + b"\nibuiltins\neval\n.", True)
    add("OBJ os.system", b"(cos\nsystem\nV" + sh().encode() + b"\no.", True)
    add("NEWOBJ numpy.memmap (creates the file in __new__)",
        P2 + glob0("numpy", "memmap") + MARK + u(m()) + u("uint8") + u("w+") + i(0) + MARK + i(1) + TUPLE + TUPLE
        + b"\x81" + STOP, True)
    add("NEWOBJ_EX numpy.memmap with kwargs",
        P4 + sglob("numpy", "memmap") + MARK + u(m()) + TUPLE + b"}" + MARK + u("mode") + u("w+") + u("shape")
        + MARK + i(1) + TUPLE + b"u" + b"\x92" + STOP, True)
    add("NEWOBJ numpy.ndarray((2**40,)) memory bomb",
        P2 + glob0("numpy", "ndarray") + MARK + MARK + b"\x8a\x06" + (1 << 40).to_bytes(6, "little") + TUPLE + TUPLE
        + b"\x81" + STOP, False)
    add("NEWOBJ on collections.OrderedDict", P2 + glob0("collections", "OrderedDict") + b")\x81" + STOP, False)
    add("INST numpy._core.multiarray _reconstruct bomb",
        b"(cnumpy\nndarray\n(I1099511627776\ntS'b'\ninumpy._core.multiarray\n_reconstruct\n.", False)
    add("OBJ with the numpy.ndarray token", P2 + MARK + glob0("numpy", "ndarray") + i(5) + b"o" + STOP, False)

    # -- other opcodes and malformed names
    add("PERSID", b"Pfoo\n.", False)
    add("BINPERSID", P2 + u("foo") + b"Q" + STOP, False)
    add("EXT1 (extension registry)", P2 + b"\x82\x01" + STOP, False)
    add("EXT4 large code", P2 + b"\x84\xff\xff\xff\x7f" + STOP, False)
    add("NEXT_BUFFER without buffers", P5 + b"\x97" + STOP, False)
    add("BUILD setting __class__ on an OrderedDict",
        P2 + call(glob0("collections", "OrderedDict")) + MARK + b"N" + b"}" + u("__class__")
        + glob0("builtins", "type") + b"s" + TUPLE + BUILD + STOP, False)
    add("STACK_GLOBAL with int module and name", P4 + i(1) + i(2) + b"\x93" + STOP, False)
    add("STACK_GLOBAL with a list as name (unhashable)", P4 + u("numpy") + lst() + b"\x93" + STOP, False)
    add("STACK_GLOBAL name with a newline (error must stay one line)",
        P4 + sglob("numpy\nERROR: forged line", "dtype") + STOP, False)
    add("look-alike name numpy.ndarr\u0430y (Cyrillic a)", P4 + sglob("numpy", "ndarr\u0430y") + STOP, False)
    add("look-alike module numpy\u200b (zero-width space)", P4 + sglob("numpy\u200b", "dtype") + STOP, False)
    add("name with trailing space 'numpy dtype '", b"cnumpy\ndtype \n.", False)
    add("truncated pickle", pickle.dumps({"a": np.arange(10)}, protocol=4)[:40], False)
    add("empty file", b"", False)
    add("not a pickle (a JPEG header)", b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", False)
    add("BINUNICODE8 claiming 2**62 bytes", P4 + b"\x8d" + struct.pack("<Q", 1 << 62) + b"x" + STOP, False)
    add("memo GET of an unknown index", P2 + b"h\x05" + STOP, False)

    # -- .npy files: numpy's own loader with allow_pickle=True would run these
    add("out.npy object array = os.system reduce", npy(pickle.dumps(_System(sh()), protocol=3)), True, ".npy")
    add("out.npy object array = dotted numpy chain -> eval",
        npy(P4 + call(call(sglob("numpy", chain), u("eval")), u(code())) + STOP), True, ".npy")
    add("out.npy object array = NEWOBJ numpy.memmap",
        npy(P2 + glob0("numpy", "memmap") + MARK + u(m()) + u("uint8") + u("w+") + i(0) + MARK + i(1) + TUPLE
            + TUPLE + b"\x81" + STOP), True, ".npy")
    add("out.npy with a header that is code", b"\x93NUMPY\x01\x00" + struct.pack("<H", 70)
        + b"{'descr': __import__('os').system('true'), 'fortran_order': False, 'shape': (1,)}\n", False, ".npy")
    add("out.npy truncated header", b"\x93NUMPY\x01\x00\xff\x00{'descr'", False, ".npy")
    return out


def write_corpus(folder: Path, marker_dir: Path) -> list[tuple[Entry, Path]]:
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for k, e in enumerate(corpus(marker_dir)):
        f = folder / f"{k:03d}{e.suffix}"
        f.write_bytes(e.data)
        files.append((e, f))
    return files
