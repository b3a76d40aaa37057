"""pandas DataFrames in PyTables HDF5 files, read without unpickling.

``DataFrame.to_hdf`` (which DeepLabCut uses for every ``.h5`` it writes)
stores the numbers as plain HDF5 arrays, but the description of the
columns -- which column is ``(scorer, bodypart, "x")`` -- partly as Python
*pickles* inside PyTables attributes. ``pickle.loads`` on such an attribute
runs whatever the file's author put there (a pickle can call any importable
function: ``os.system`` included), so opening an untrusted ``.h5`` with
``pandas.read_hdf`` is running untrusted code. labpipe never does that:

* :func:`safe_loads` is a small pickle *parser* of its own. It understands
  the opcodes that build plain values -- lists, tuples, dicts, ``str``,
  ``bytes``, ``int``, ``float``, ``bool`` and ``None``, for pickle protocols
  0 to 5 -- and refuses every opcode that names, calls or builds an object
  (``GLOBAL``, ``STACK_GLOBAL``, ``REDUCE``, ``BUILD``, ``INST``, ``OBJ``,
  ``NEWOBJ``, extension codes, persistent ids, out-of-band buffers; sets
  too, which no pandas attribute uses) with :class:`RefusedPickle`, an
  :class:`~labpipe.errors.InputError`. Nothing in it imports or calls
  anything named by the data, so a refused pickle has had no effect.
* :func:`read_frame` reads the DataFrame itself with h5py, in either of the
  two layouts pandas writes.

The two layouts
---------------
``format="fixed"`` (group attribute ``pandas_type = "frame"``)
    Column labels are datasets: a MultiIndex of ``n`` levels is
    ``axis0_level0 .. axis0_level{n-1}`` (the distinct labels of each level,
    fixed-width byte strings for text) and ``axis0_label0 ..`` (one integer
    code per column into its level; -1 for a missing label). A plain index
    is one dataset ``axis0``. The row index is ``axis1`` (or
    ``axis1_level*`` / ``axis1_label*``). Values are in blocks, one per
    dtype: ``block{k}_values`` with its own column labels ``block{k}_items``
    (same encoding as ``axis0``), stored transposed -- rows first -- when
    the dataset's ``transposed`` attribute is true. Level names are the
    ``name`` attribute of each ``*_level{i}`` dataset. Strings here are
    plain HDF5 strings, not pickles; only the ``name`` of an unnamed level
    is the pickled ``None`` (``b"N."``).
``format="table"`` (``pandas_type = "frame_table"``)
    One compound dataset ``table`` with a field ``index`` (the row index)
    and one field ``values_block_{k}`` per dtype block, each ``(rows,
    columns_of_block)``. The column labels exist only as pickled group
    attributes: ``non_index_axes`` = ``[(1, [label, ...])]`` (all columns,
    in order; a MultiIndex label is a tuple), ``values_cols`` = the block
    field names, and on the ``table`` dataset ``values_block_{k}_kind`` =
    the labels of block ``k``. Level names are in the pickled dict ``info``
    (``info[1]["names"]``). Every DeepLabCut ``.h5`` seen so far
    (2019-2022, keys ``df_with_missing`` and ``tracks``) is of this kind,
    with protocol-0 (text) pickles.
"""

from __future__ import annotations

import codecs
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from labpipe.errors import InputError, first_line

#: Largest attribute pickle accepted (a 1000-column MultiIndex is ~60 kB).
MAX_PICKLE_BYTES = 16 * 1024 * 1024


class RefusedPickle(InputError):
    """A pickle that would import, call or build an object: refused, never run."""


class _Mark:
    """The MARK sentinel on the parse stack."""


_MARK = _Mark()

# Opcodes refused by name, so the error says what the pickle tried to do.
_REFUSED = {
    b"c": "GLOBAL (imports a named object)",
    b"\x93": "STACK_GLOBAL (imports a named object)",
    b"R": "REDUCE (calls an object)",
    b"b": "BUILD (sets an object's state)",
    b"i": "INST (builds an instance of a named class)",
    b"o": "OBJ (builds an instance of a class)",
    b"\x81": "NEWOBJ (builds an instance of a class)",
    b"\x92": "NEWOBJ_EX (builds an instance of a class)",
    b"\x82": "EXT1 (imports a registered object)",
    b"\x83": "EXT2 (imports a registered object)",
    b"\x84": "EXT4 (imports a registered object)",
    b"P": "PERSID (asks the loader for an external object)",
    b"Q": "BINPERSID (asks the loader for an external object)",
    b"\x97": "NEXT_BUFFER (out-of-band buffer)",
    b"\x98": "READONLY_BUFFER (out-of-band buffer)",
    b"\x8f": "EMPTY_SET (sets are not plain data here)",
    b"\x90": "ADDITEMS (sets are not plain data here)",
    b"\x91": "FROZENSET (sets are not plain data here)",
}


def safe_loads(data: bytes, path: str | Path = "<bytes>", where: str | None = None) -> Any:
    """Decode a pickle that holds only plain data, refusing anything else.

    Parameters
    ----------
    data
        The pickle (any protocol 0-5).
    path, where
        Named in errors: the file and the attribute the pickle came from.

    Returns
    -------
    The value: nested lists, tuples and dicts of ``str``, ``bytes``,
    ``int``, ``float``, ``bool`` and ``None``. Protocol-0 ``S`` strings
    (Python 2's ``str``) come back as ``str`` (UTF-8, else Latin-1), as
    pandas would see them.

    Raises
    ------
    RefusedPickle
        (an :class:`InputError`) for an opcode that imports, calls or builds
        objects, naming it and its byte offset. No code named by the pickle
        is ever imported or run: the parser only ever appends to lists.
    InputError
        For a truncated or malformed pickle.
    """
    return _Parser(bytes(data), str(path), where).run()


class _Parser:
    def __init__(self, data: bytes, path: str, where: str | None) -> None:
        if len(data) > MAX_PICKLE_BYTES:
            raise InputError(path, f"pickled attribute of {len(data)} bytes is larger than {MAX_PICKLE_BYTES}", where)
        self.data = data
        self.pos = 0
        self.path = path
        self.where = where
        self.stack: list[Any] = []
        self.marks: list[int] = []
        self.memo: dict[int, Any] = {}

    # ------------------------------------------------------------ helpers
    def fail(self, problem: str) -> InputError:
        return InputError(self.path, f"{problem} (pickled PyTables attribute; labpipe never unpickles objects)",
                          self.where)

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise self.fail(f"pickle is truncated at byte {self.pos}")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def line(self) -> bytes:
        end = self.data.find(b"\n", self.pos)
        if end < 0:
            raise self.fail(f"pickle is truncated at byte {self.pos} (text argument without newline)")
        out = self.data[self.pos : end]
        self.pos = end + 1
        return out

    def uint(self, n: int) -> int:
        return int.from_bytes(self.take(n), "little", signed=False)

    def pop(self) -> Any:
        if not self.stack or self.stack[-1] is _MARK:
            raise self.fail(f"malformed pickle: empty stack at byte {self.pos}")
        return self.stack.pop()

    def pop_mark(self) -> list[Any]:
        if not self.marks:
            raise self.fail(f"malformed pickle: no MARK at byte {self.pos}")
        k = self.marks.pop()
        items = self.stack[k + 1 :]
        del self.stack[k:]
        return items

    def top(self) -> Any:
        if not self.stack or self.stack[-1] is _MARK:
            raise self.fail(f"malformed pickle: empty stack at byte {self.pos}")
        return self.stack[-1]

    def push(self, value: Any) -> None:
        self.stack.append(value)

    def text(self, raw: bytes) -> str:
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            return raw.decode("latin-1")

    def number(self, raw: bytes, kind: type) -> Any:
        try:
            return kind(raw)
        except ValueError:
            raise self.fail(f"malformed number {raw[:40]!r} at byte {self.pos}") from None

    def container(self, kind: str) -> Any:
        c = self.top()
        ok = {"list": list, "dict": dict}[kind]
        if not isinstance(c, ok):
            raise self.fail(f"malformed pickle: appending to a {type(c).__name__}, not a {kind}, at byte {self.pos}")
        return c

    def setitems(self, d: dict[Any, Any], items: list[Any]) -> None:
        if len(items) % 2:
            raise self.fail(f"malformed pickle: odd number of dict items at byte {self.pos}")
        try:
            for k in range(0, len(items), 2):
                d[items[k]] = items[k + 1]
        except TypeError:
            raise self.fail(f"malformed pickle: unhashable dict key at byte {self.pos}") from None

    # -------------------------------------------------------------- parse
    def run(self) -> Any:
        data = self.data
        while True:
            if self.pos >= len(data):
                raise self.fail("pickle is truncated (no STOP opcode)")
            at = self.pos
            op = data[at : at + 1]
            self.pos += 1
            if op in _REFUSED:
                raise RefusedPickle(
                    self.path,
                    f"refused pickle opcode {_REFUSED[op]} at byte {at}: labpipe reads only plain lists, tuples, "
                    "dicts, strings and numbers from PyTables attributes and never unpickles objects "
                    "(this file may have been crafted to run code when opened with pandas.read_hdf)",
                    self.where,
                )
            if op == b".":  # STOP
                value = self.pop()
                return value
            self.step(op, at)

    def step(self, op: bytes, at: int) -> None:  # noqa: C901 - one opcode table
        if op == b"\x80":  # PROTO
            proto = self.uint(1)
            if proto > 5:
                raise self.fail(f"unsupported pickle protocol {proto}")
        elif op == b"\x95":  # FRAME
            self.take(8)
        elif op == b"(":  # MARK
            self.marks.append(len(self.stack))
            self.stack.append(_MARK)
        elif op == b"0":  # POP
            if self.stack and self.stack[-1] is _MARK:
                self.pop_mark()
            else:
                self.pop()
        elif op == b"1":  # POP_MARK
            self.pop_mark()
        elif op == b"2":  # DUP
            self.push(self.top())
        # ---- constants
        elif op == b"N":
            self.push(None)
        elif op == b"\x88":
            self.push(True)
        elif op == b"\x89":
            self.push(False)
        elif op == b"I":  # INT (text); I00 / I01 are False / True
            raw = self.line()
            if raw == b"00":
                self.push(False)
            elif raw == b"01":
                self.push(True)
            else:
                self.push(self.number(raw, int))
        elif op == b"L":  # LONG (text, Python 2 style trailing L)
            raw = self.line()
            self.push(self.number(raw[:-1] if raw.endswith(b"L") else raw, int))
        elif op == b"F":  # FLOAT (text)
            self.push(self.number(self.line(), float))
        elif op == b"J":
            self.push(int.from_bytes(self.take(4), "little", signed=True))
        elif op == b"K":
            self.push(self.uint(1))
        elif op == b"M":
            self.push(self.uint(2))
        elif op == b"\x8a":  # LONG1
            self.push(int.from_bytes(self.take(self.uint(1)), "little", signed=True))
        elif op == b"\x8b":  # LONG4
            self.push(int.from_bytes(self.take(self.uint(4)), "little", signed=True))
        elif op == b"G":
            self.push(struct.unpack(">d", self.take(8))[0])
        # ---- strings and bytes
        elif op == b"V":  # UNICODE (raw-unicode-escape text)
            try:
                self.push(self.line().decode("raw-unicode-escape"))
            except UnicodeDecodeError:
                raise self.fail(f"malformed text string at byte {at}") from None
        elif op == b"S":  # STRING: a quoted Python 2 repr
            raw = self.line()
            if len(raw) < 2 or raw[:1] not in (b"'", b'"') or raw[-1:] != raw[:1]:
                raise self.fail(f"malformed quoted string at byte {at}")
            try:
                self.push(self.text(codecs.escape_decode(raw[1:-1])[0]))
            except ValueError:
                raise self.fail(f"malformed quoted string at byte {at}") from None
        elif op in (b"X", b"\x8c", b"\x8d"):  # BINUNICODE, SHORT_BINUNICODE, BINUNICODE8
            n = self.uint({b"X": 4, b"\x8c": 1, b"\x8d": 8}[op])
            try:
                self.push(self.take(n).decode("utf-8", errors="surrogatepass"))
            except UnicodeDecodeError:
                raise self.fail(f"malformed UTF-8 string at byte {at}") from None
        elif op in (b"T", b"U"):  # BINSTRING, SHORT_BINSTRING (Python 2 str)
            self.push(self.text(self.take(self.uint(4 if op == b"T" else 1))))
        elif op in (b"B", b"C", b"\x8e", b"\x96"):  # BINBYTES, SHORT_BINBYTES, BINBYTES8, BYTEARRAY8
            n = self.uint({b"B": 4, b"C": 1, b"\x8e": 8, b"\x96": 8}[op])
            self.push(self.take(n))
        # ---- containers
        elif op == b"]":
            self.push([])
        elif op == b")":
            self.push(())
        elif op == b"}":
            self.push({})
        elif op == b"l":
            self.push(self.pop_mark())
        elif op == b"t":
            self.push(tuple(self.pop_mark()))
        elif op in (b"\x85", b"\x86", b"\x87"):  # TUPLE1..3
            n = op[0] - 0x84
            items = [self.pop() for _ in range(n)][::-1]
            self.push(tuple(items))
        elif op == b"d":
            d: dict[Any, Any] = {}
            self.setitems(d, self.pop_mark())
            self.push(d)
        elif op == b"a":
            value = self.pop()
            self.container("list").append(value)
        elif op == b"e":
            items = self.pop_mark()
            self.container("list").extend(items)
        elif op == b"s":
            value = self.pop()
            key = self.pop()
            self.setitems(self.container("dict"), [key, value])
        elif op == b"u":
            items = self.pop_mark()
            self.setitems(self.container("dict"), items)
        # ---- memo
        elif op == b"p":
            self.memo[self.number(self.line(), int)] = self.top()
        elif op == b"q":
            self.memo[self.uint(1)] = self.top()
        elif op == b"r":
            self.memo[self.uint(4)] = self.top()
        elif op == b"\x94":  # MEMOIZE
            self.memo[len(self.memo)] = self.top()
        elif op in (b"g", b"h", b"j"):
            key = self.number(self.line(), int) if op == b"g" else self.uint(1 if op == b"h" else 4)
            if key not in self.memo:
                raise self.fail(f"malformed pickle: memo entry {key} used before it is set (byte {at})")
            self.push(self.memo[key])
        else:
            raise self.fail(f"unknown or unsupported pickle opcode {op!r} at byte {at}")


# ------------------------------------------------------------ attributes
def looks_pickled(value: Any) -> bool:
    """True for an attribute value that PyTables would try to unpickle.

    PyTables pickles every attribute that is not a NumPy scalar or array
    (lists, tuples, dicts, ``None``); h5py shows such an attribute as a byte
    string (or an opaque ``void`` value). PyTables' own test is the same as
    this one: a non-empty byte string ending in the STOP opcode ``.``, other
    than ``b"0"``/``b"0."``.
    """
    raw = _raw_bytes(value)
    return raw is not None and raw.endswith(b".") and raw not in (b"0", b"0.")


def _raw_bytes(value: Any) -> bytes | None:
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value)
    if isinstance(value, np.void):
        return value.tobytes()
    if isinstance(value, np.ndarray) and value.dtype.kind in "SV" and value.size == 1:
        return value.reshape(()).item() if value.dtype.kind == "S" else value.tobytes()
    return None


def attr(node: h5py.HLObject, name: str, path: str | Path, default: Any = None) -> Any:
    """A PyTables attribute as Python, decoding pickles with :func:`safe_loads`.

    Byte strings that are not pickles come back as ``str``; NumPy scalars as
    Python scalars; a missing attribute as ``default``.
    """
    where = f"{node.name} attribute {name!r}"
    try:
        if name not in node.attrs:
            return default
        value = node.attrs[name]
    except (OSError, TypeError, ValueError) as exc:
        raise InputError(path, f"cannot read attribute: {first_line(exc)}", where) from None
    if isinstance(value, h5py.Empty):
        return ""
    if looks_pickled(value):
        try:
            return safe_loads(_raw_bytes(value) or b"", path, where)
        except RefusedPickle:
            raise
        except InputError:
            pass  # a plain string that happens to end in "." (PyTables keeps those as they are)
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", errors="replace")
    if isinstance(value, np.generic):
        return value.item()
    return value


# ------------------------------------------------------------ DataFrames
@dataclass
class PandasFrame:
    """A DataFrame's contents as read from a pandas HDF5 group.

    Attributes
    ----------
    key
        The pandas key (group path), e.g. ``"/df_with_missing"``.
    layout
        ``"fixed"`` or ``"table"``.
    columns
        One label per column; a MultiIndex label is a tuple of strings.
    level_names
        Names of the column levels (``None`` where unnamed or unknown).
    index
        The row index, ``(rows,)`` (integers for DeepLabCut video output).
    index_kind
        ``"integer"``, ``"float"``, ``"string"`` or ``"multi"`` (a row MultiIndex).
    values
        ``(rows, columns)`` float64, NaN where pandas had NaN.
    """

    key: str
    layout: str
    columns: list[Any]
    level_names: list[str | None]
    index: NDArray[Any]
    index_kind: str
    values: NDArray[np.float64]


def pandas_groups(f: h5py.File) -> list[str]:
    """Paths of every group that pandas wrote a DataFrame into (``frame``/``frame_table``)."""
    found: list[str] = []

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Group) and _pandas_type(obj) in ("frame", "frame_table"):
            found.append("/" + name)

    if _pandas_type(f) in ("frame", "frame_table"):
        found.append("/")
    f.visititems(visit)
    return found


def _pandas_type(g: h5py.Group) -> str | None:
    try:
        v = g.attrs.get("pandas_type")
    except (OSError, TypeError, ValueError):
        return None
    if isinstance(v, (bytes, np.bytes_)):
        return bytes(v).decode("ascii", errors="replace")
    return v if isinstance(v, str) else None


def read_frame(f: h5py.File, key: str, path: str | Path) -> PandasFrame:
    """Read the DataFrame pandas stored under ``key`` (see the module docstring).

    Raises
    ------
    InputError
        Naming the dataset or attribute, for a layout other than pandas'
        ``fixed``/``table`` DataFrame, a non-numeric value block, columns
        that do not add up, a refused pickle, or a truncated dataset.
    """
    g = f[key]
    kind = _pandas_type(g)
    if kind == "frame":
        return _read_fixed(g, key, path)
    if kind == "frame_table":
        return _read_table(g, key, path)
    raise InputError(path, f"pandas_type {kind!r} is not a DataFrame (expected 'frame' or 'frame_table')", key)


def _dataset(g: h5py.Group, name: str, path: str | Path) -> NDArray[Any]:
    where = f"{g.name.rstrip('/')}/{name}"
    if name not in g:
        raise InputError(path, "required dataset is missing", where)
    obj = g[name]
    if not isinstance(obj, h5py.Dataset):
        raise InputError(path, "expected a dataset, found a group", where)
    if obj.dtype.kind == "O" or h5py.check_vlen_dtype(obj.dtype) is not None:
        raise InputError(path, "holds variable-length (pickled) Python objects; labpipe reads only numbers "
                               "and fixed-width strings here", where)
    try:
        return obj[()]
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(path, f"cannot read dataset (truncated file?): {first_line(exc)}", where) from None


def _decode_labels(arr: NDArray[Any], encoding: str) -> list[Any]:
    if arr.dtype.kind == "S":
        return [x.decode(encoding, errors="replace") for x in arr.tolist()]
    if arr.dtype.kind == "U":
        return [str(x) for x in arr.tolist()]
    return arr.tolist()


def _read_fixed_index(g: h5py.Group, key: str, path: str | Path, encoding: str) -> tuple[list[Any], list[str | None], str]:
    """An index written by pandas' ``write_index``: labels, level names, kind."""
    variety = attr(g, f"{key}_variety", path, "regular")
    if variety == "multi":
        n = attr(g, f"{key}_nlevels", path)
        if not isinstance(n, int) or n < 1:
            raise InputError(path, f"attribute {key}_nlevels is {n!r}, expected a positive integer", g.name)
        levels, names, codes = [], [], []
        for i in range(n):
            levels.append(_decode_labels(_dataset(g, f"{key}_level{i}", path), encoding))
            name = attr(g[f"{key}_level{i}"], "name", path)
            names.append(name if isinstance(name, str) and name else None)
            codes.append(np.asarray(_dataset(g, f"{key}_label{i}", path), dtype=np.int64))
        if len({len(c) for c in codes}) != 1:
            raise InputError(path, f"the {n} code arrays {key}_label* have different lengths", g.name)
        labels = []
        for k in range(len(codes[0])):
            label = []
            for lev, code in zip(levels, codes):
                c = int(code[k])
                if c >= len(lev):
                    raise InputError(path, f"code {c} is out of range for {len(lev)} labels", f"{g.name}/{key}_label")
                label.append(lev[c] if c >= 0 else "")
            labels.append(tuple(label))
        return labels, names, "multi"
    if variety != "regular":
        raise InputError(path, f"index variety {variety!r} is not supported (expected 'regular' or 'multi')", g.name)
    arr = _dataset(g, key, path)
    name = attr(g[key], "name", path)
    kind = attr(g[key], "kind", path, "")
    return _decode_labels(arr, encoding), [name if isinstance(name, str) and name else None], str(kind)


def _read_fixed(g: h5py.Group, key: str, path: str | Path) -> PandasFrame:
    encoding = attr(g, "encoding", path, "UTF-8") or "UTF-8"
    ndim = attr(g, "ndim", path, 2)
    if ndim != 2:
        raise InputError(path, f"a pandas object of {ndim} dimensions, expected a 2-D DataFrame", key)
    columns, level_names, _ = _read_fixed_index(g, "axis0", path, encoding)
    index: NDArray[Any]
    if attr(g, "axis1_variety", path, "regular") == "multi":
        rows_labels, _, _ = _read_fixed_index(g, "axis1", path, encoding)
        index = np.array(["/".join(map(str, r)) for r in rows_labels], dtype=object)
        index_kind = "multi"
    else:
        index = _dataset(g, "axis1", path)
        index_kind = str(attr(g["axis1"], "kind", path, "") or ("integer" if index.dtype.kind in "iu" else ""))
        if index.dtype.kind == "S":
            index = np.array(_decode_labels(index, encoding), dtype=object)
            index_kind = "string"
    nblocks = attr(g, "nblocks", path)
    if not isinstance(nblocks, int) or nblocks < 0:
        raise InputError(path, f"attribute nblocks is {nblocks!r}, expected a non-negative integer", key)
    position = _positions(columns, path, key)
    values = np.full((len(index), len(columns)), np.nan)
    filled = np.zeros(len(columns), dtype=bool)
    for k in range(nblocks):
        name = f"block{k}_values"
        where = f"{g.name}/{name}"
        block = _dataset(g, name, path)
        if block.dtype.kind not in "fiub":
            raise InputError(path, f"value block of dtype {block.dtype} is not numeric", where)
        items, _, _ = _read_fixed_index(g, f"block{k}_items", path, encoding)
        transposed = bool(attr(g[name], "transposed", path, False))
        block = block if transposed else block.T  # now (rows, items)
        if block.ndim != 2 or block.shape != (len(index), len(items)):
            raise InputError(path, f"value block has shape {block.shape}, expected {(len(index), len(items))} "
                                   f"(rows x columns of block {k})", where)
        cols = _place(items, position, path, where)
        values[:, cols] = block
        filled[cols] = True
    if not filled.all():
        missing = [columns[c] for c in np.flatnonzero(~filled)[:4]]
        raise InputError(path, f"{int((~filled).sum())} columns have no value block (e.g. {missing})", key)
    return PandasFrame(key, "fixed", columns, level_names, index, index_kind, values)


_SCALARS = (str, bytes, int, float, type(None))


def _check_label(label: Any, path: str | Path, where: str) -> Any:
    """A column label must be a scalar or a flat tuple of scalars (pickles can build anything else)."""
    label = _as_label(label)
    parts = label if isinstance(label, tuple) else (label,)
    if not all(isinstance(p, _SCALARS) for p in parts):
        raise InputError(path, f"column label {str(label)[:80]} is not a string or a tuple of strings", where)
    return label


def _positions(columns: list[Any], path: str | Path, where: str) -> dict[Any, int]:
    position: dict[Any, int] = {}
    for c, label in enumerate(columns):
        label = _check_label(label, path, where)
        if label in position:
            raise InputError(path, f"column {label!r} appears twice", where)
        position[label] = c
    return position


def _place(items: list[Any], position: dict[Any, int], path: str | Path, where: str) -> NDArray[np.intp]:
    labels = [_check_label(it, path, where) for it in items]
    try:
        return np.array([position[lab] for lab in labels], dtype=np.intp)
    except KeyError as exc:
        raise InputError(path, f"block column {exc.args[0]!r} is not one of the frame's columns", where) from None


def _as_label(label: Any) -> Any:
    return tuple(label) if isinstance(label, list) else label


def _read_table(g: h5py.Group, key: str, path: str | Path) -> PandasFrame:
    table_type = attr(g, "table_type", path, "")
    if table_type not in ("appendable_frame", "appendable_multiframe"):
        raise InputError(path, f"table_type {table_type!r} is not a DataFrame table", key)
    non_index = attr(g, "non_index_axes", path)
    if not (isinstance(non_index, list) and len(non_index) == 1 and isinstance(non_index[0], tuple)
            and len(non_index[0]) == 2 and isinstance(non_index[0][1], list)):
        raise InputError(path, "attribute non_index_axes is not [(axis, [column labels])]",
                         f"{key} attribute 'non_index_axes'")
    columns = [_check_label(c, path, f"{key} attribute 'non_index_axes'") for c in non_index[0][1]]
    info = attr(g, "info", path, {})
    level_names: list[str | None] = []
    if isinstance(info, dict) and isinstance(info.get(1), dict):
        names = info[1].get("names")
        if isinstance(names, list):
            level_names = [n if isinstance(n, str) and n else None for n in names]
    if not level_names:
        depth = len(columns[0]) if columns and isinstance(columns[0], tuple) else 1
        level_names = [None] * depth
    values_cols = attr(g, "values_cols", path)
    if not (isinstance(values_cols, list) and all(isinstance(v, str) for v in values_cols)):
        raise InputError(path, "attribute values_cols is not a list of block names", f"{key} attribute 'values_cols'")
    if "table" not in g or not isinstance(g["table"], h5py.Dataset):
        raise InputError(path, "required dataset is missing", f"{key}/table")
    dset = g["table"]
    fields = dset.dtype.names or ()
    where = f"{dset.name}"
    if "index" not in fields:
        raise InputError(path, f"table has no 'index' field (fields: {', '.join(fields)})", where)
    if table_type == "appendable_multiframe":
        index_kind = "multi"
    else:
        index_kind = str(attr(dset, "index_kind", path, "") or "")
    try:
        index = dset.fields("index")[()]
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(path, f"cannot read dataset (truncated file?): {first_line(exc)}", where) from None
    if index.dtype.kind == "S":
        index = np.array(_decode_labels(index, attr(g, "encoding", path, "UTF-8") or "UTF-8"), dtype=object)
        index_kind = index_kind or "string"
    position = _positions(columns, path, key)
    values = np.full((len(index), len(columns)), np.nan)
    filled = np.zeros(len(columns), dtype=bool)
    for name in values_cols:
        if name not in fields:
            raise InputError(path, f"block {name!r} listed in values_cols is not a field of the table", where)
        sub = dset.dtype.fields[name][0]
        if sub.base.kind not in "fiub":
            raise InputError(path, f"value block {name!r} of dtype {sub} is not numeric", where)
        try:
            block = dset.fields(name)[()]
        except (OSError, ValueError, TypeError) as exc:
            raise InputError(path, f"cannot read field {name!r} (truncated file?): {first_line(exc)}",
                             where) from None
        block = block.reshape(len(index), -1)
        items = attr(dset, f"{name}_kind", path)
        if items is None and len(values_cols) == 1:
            items = columns
        if not isinstance(items, list) or len(items) != block.shape[1]:
            raise InputError(path, f"attribute {name}_kind does not list the block's {block.shape[1]} columns", where)
        cols = _place(items, position, path, f"{where} attribute '{name}_kind'")
        values[:, cols] = block
        filled[cols] = True
    if not filled.all():
        missing = [columns[c] for c in np.flatnonzero(~filled)[:4]]
        raise InputError(path, f"{int((~filled).sum())} columns are in no value block (e.g. {missing}); "
                               "a DataFrame with text data columns is not a pose table", key)
    return PandasFrame(key, "table", columns, level_names, np.asarray(index), index_kind, values)
