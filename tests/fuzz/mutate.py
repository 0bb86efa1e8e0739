"""Seeded mutators: bytes, JSON-like trees, TOML-like text.

Every function takes a ``numpy.random.Generator`` so a run is reproducible from its seed; none
uses global randomness.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Rng = np.random.Generator

#: Byte values that often sit on a parser's edges (msgpack type markers, sign bits, ...).
_INTERESTING_BYTES = bytes(
    [0x00, 0x01, 0x7F, 0x80, 0xFF, 0xC0, 0xC1, 0xC2, 0xC3, 0xCA, 0xCB, 0xCC, 0xCF, 0xD0, 0xD3,
     0xD9, 0xDA, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF, 0x90, 0x9F, 0x80, 0x8F, 0xA0, 0xBF, 0xE0]
)

#: Floats a validator must handle.
EXTREME_FLOATS = (
    math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 1.7976931348623157e308,
    5e-324, -5e-324, 1e-300, 1e30, -1e30, 1e9, 2.0**53, 0.5, 1.0, -1.0,
)
#: Integers a validator must handle (msgpack carries -2**63 .. 2**64-1).
EXTREME_INTS = (
    0, 1, -1, 255, 256, -129, 2**31 - 1, 2**31, -(2**31), 2**32, 2**53 + 1, 2**63 - 1, 2**63,
    2**64 - 1, -(2**63),
)


def random_bytes(rng: Rng, max_len: int = 256) -> bytes:
    """Uniformly random bytes of random length 0..max_len."""
    n = int(rng.integers(0, max_len + 1))
    return rng.integers(0, 256, n, dtype=np.uint8).tobytes()


def mutate_bytes(data: bytes, rng: Rng, max_ops: int = 8) -> tuple[bytes, str]:
    """1..max_ops random edits of ``data``; returns the bytes and the first edit's name."""
    buf = bytearray(data)
    first = ""
    for _ in range(int(rng.integers(1, max_ops + 1))):
        op = int(rng.integers(0, 10))
        n = len(buf)
        if op == 0 and n:  # flip one bit
            i = int(rng.integers(0, n))
            buf[i] ^= 1 << int(rng.integers(0, 8))
            name = "bitflip"
        elif op == 1 and n:  # set a random byte
            buf[int(rng.integers(0, n))] = int(rng.integers(0, 256))
            name = "byteset"
        elif op == 2 and n:  # set an interesting byte
            buf[int(rng.integers(0, n))] = _INTERESTING_BYTES[int(rng.integers(0, len(_INTERESTING_BYTES)))]
            name = "interesting"
        elif op == 3:  # insert garbage
            i = int(rng.integers(0, n + 1))
            buf[i:i] = random_bytes(rng, 32)
            name = "insert"
        elif op == 4 and n:  # delete a range
            i = int(rng.integers(0, n))
            del buf[i : i + int(rng.integers(1, 33))]
            name = "delete"
        elif op == 5 and n:  # duplicate a range
            i = int(rng.integers(0, n))
            j = min(n, i + int(rng.integers(1, 65)))
            k = int(rng.integers(0, n + 1))
            buf[k:k] = buf[i:j]
            name = "duplicate"
        elif op == 6 and n:  # truncate
            del buf[int(rng.integers(0, n)) :]
            name = "truncate"
        elif op == 7 and n:  # zero a range
            i = int(rng.integers(0, n))
            j = min(n, i + int(rng.integers(1, 65)))
            buf[i:j] = bytes(j - i)
            name = "zero"
        elif op == 8 and n >= 2:  # swap two bytes
            i, j = (int(x) for x in rng.integers(0, n, 2))
            buf[i], buf[j] = buf[j], buf[i]
            name = "swap"
        else:  # overwrite with a little-endian extreme integer
            v = EXTREME_INTS[int(rng.integers(0, len(EXTREME_INTS)))] % 2**64
            i = int(rng.integers(0, n + 1))
            buf[i : i + 8] = v.to_bytes(8, "little")
            name = "int64"
        first = first or name
    return bytes(buf), first


def random_scalar(rng: Rng, toml: bool = False) -> Any:
    """A random JSON scalar (or TOML-expressible scalar with ``toml``)."""
    k = int(rng.integers(0, 7))
    if k == 0:
        return None if not toml else ""
    if k == 1:
        return bool(rng.integers(0, 2))
    if k == 2:
        return EXTREME_INTS[int(rng.integers(0, len(EXTREME_INTS)))] if not toml else int(
            rng.choice([0, 1, -1, 2, 252, 253, 4095, 4096, 2**31, -(2**63), 2**63 - 1]))
    if k == 3:
        return int(rng.integers(-5, 5000))
    if k == 4:
        return EXTREME_FLOATS[int(rng.integers(0, len(EXTREME_FLOATS)))]
    if k == 5:
        return float(rng.normal() * 10.0 ** int(rng.integers(-3, 6)))
    choices = ["", "x", "mammoth", "head_pitch", "XM430-W350", "torque_off", "\x00", "é" * 3,
               "a" * 300, "arrays/b.npy", "profile.json", "float64", "<f8", "int64"]
    return choices[int(rng.integers(0, len(choices)))]


def random_value(rng: Rng, depth: int = 0, toml: bool = False) -> Any:
    """A random JSON (or TOML) value: scalar, list or table, nested at most a few levels."""
    k = int(rng.integers(0, 10))
    if depth < 3 and k == 0:
        return [random_value(rng, depth + 1, toml) for _ in range(int(rng.integers(0, 5)))]
    if depth < 3 and k == 1:
        return {random_key(rng): random_value(rng, depth + 1, toml) for _ in range(int(rng.integers(0, 4)))}
    if k == 2:  # a long homogeneous array: size limits
        return [random_scalar(rng, toml)] * int(rng.choice([0, 1, 2, 3, 15, 45, 1000]))
    return random_scalar(rng, toml)


def random_key(rng: Rng) -> str:
    keys = ["x", "id", "values", "kind", "seq", "shape", "dtype", "file", "sha256", "names",
            "version", "format", "unknown_field", "", "creature", "servo"]
    return keys[int(rng.integers(0, len(keys)))]


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(obj, list) and len(obj) <= 64:  # don't enumerate big numeric arrays
        for i, v in enumerate(obj):
            out.extend(_paths(v, (*prefix, i)))
    elif isinstance(obj, list):
        for i in (0, len(obj) - 1):
            out.extend(_paths(obj[i], (*prefix, i)))
    return out


def mutate_tree(obj: Any, rng: Rng, toml: bool = False, max_ops: int = 3, copy: bool = True) -> tuple[Any, str]:
    """Random edits of a nested dict/list tree (a deep copy unless ``copy`` is false): replace a
    value with a random one (type swap), delete a key or item, add an unknown key, duplicate or
    shrink a list."""
    import copy as _copy

    if copy:
        obj = _copy.deepcopy(obj)
    first = ""
    for _ in range(int(rng.integers(1, max_ops + 1))):
        paths = _paths(obj)
        path = paths[int(rng.integers(0, len(paths)))]
        if not path:
            if isinstance(obj, dict):
                obj[random_key(rng)] = random_value(rng, toml=toml)
                first = first or "add-key"
            continue
        parent = obj
        for p in path[:-1]:
            parent = parent[p]
        key = path[-1]
        op = int(rng.integers(0, 6))
        if op <= 2:
            parent[key] = random_value(rng, toml=toml)
            name = "replace"
        elif op == 3:
            del parent[key]
            name = "delete"
        elif op == 4 and isinstance(parent[key], list) and parent[key]:
            lst = parent[key]
            parent[key] = lst + lst if rng.integers(0, 2) else lst[: int(rng.integers(0, len(lst)))]
            name = "resize"
        elif isinstance(parent, dict):
            parent[random_key(rng)] = random_value(rng, toml=toml)
            name = "add-key"
        else:
            parent.insert(int(key), random_value(rng, toml=toml))
            name = "insert"
        first = first or name
    return obj, first
