"""The JSON result document (schema ``cranio.result``, version 1; docs/result_schema.md)."""
from __future__ import annotations

import json
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .face import Face

SCHEMA = "cranio.result"
SCHEMA_VERSION = 1


def result_dict(input_name: str, image_size: Optional[Sequence[int]], bundle: Any, faces: Sequence[Face],
                outputs: Optional[Sequence[Dict[str, str]]] = None, input_type: str = "image",
                extra: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """One input's result. ``image_size`` is [W, H] (None for scans); ``outputs[i]`` names face i's files."""
    d: Dict[str, Any] = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "input": input_name,
                         "input_type": input_type}
    if image_size is not None:
        d["image_size"] = [int(image_size[0]), int(image_size[1])]
    d["bundle"] = {"name": bundle.name, "version": bundle.version}
    fl: List[Dict[str, Any]] = []
    for i, f in enumerate(faces):
        fd = f.to_dict()
        fd["outputs"] = dict(outputs[i]) if outputs is not None and i < len(outputs) else {}
        fl.append(fd)
    d["faces"] = fl
    if extra:
        d.update(extra)
    return d


def error_dict(input_name: str, message: str) -> Dict[str, Any]:
    """The record printed (``cranio predict --json``) for an input that could not be read."""
    return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "input": input_name, "error": message, "faces": []}


def dumps(d: Dict[str, Any], indent: Optional[int] = None) -> str:
    # allow_nan=False: a NaN in a result is a bug upstream and must not produce invalid JSON silently
    if indent is not None:
        # json.dumps with an indent runs its pure-Python encoder (2.5 ms for a one-face result); this
        # gives its exact text for the plain types a result holds, anything else goes to json.dumps
        try:
            return _indented(d, 0, " " * indent)
        except (_Unusual, RecursionError):
            pass
    return json.dumps(d, indent=indent, allow_nan=False, ensure_ascii=False)


class _Unusual(Exception):
    """A value _indented does not format itself (json.dumps then formats it or raises its own error)."""


_encode_str = json.encoder.encode_basestring  # json.dumps' own string encoder for ensure_ascii=False
_CONST = {True: "true", False: "false", None: "null"}
_FLOAT, _LIST = {float}, {list}


def _float_rows(o: list) -> Optional[List[float]]:
    """The items of the lists in o, one after the other, if each is a non-empty list of floats; else None."""
    if 0 in set(map(len, o)):
        return None
    flat = [v for x in o for v in x]
    return flat if set(map(type, flat)) == _FLOAT else None


def _indented(o: Any, level: int, unit: str) -> str:
    t = type(o)
    if t is float:
        r = float.__repr__(o)
        if "n" in r:  # inf or nan: json.dumps raises ValueError for them
            raise _Unusual
        return r
    if t is str:
        return _encode_str(o)
    if t is int:
        return int.__repr__(o)
    if t is bool or o is None:
        return _CONST[o]
    inner = "\n" + unit * (level + 1)
    if t is list or t is tuple:
        if not o:
            return "[]"
        types = set(map(type, o))
        flat = _float_rows(o) if types == _LIST else None
        if types == _FLOAT:  # vectors of numbers: one join
            if len(o) >= _VEC_MIN:
                body = _float_text(o, len(o), "," + inner, "")
            else:
                body = ("," + inner).join(map(float.__repr__, o))
                if "n" in body:
                    raise _Unusual
        elif flat is not None:  # landmarks: rows of numbers
            inner2 = inner + unit
            close = "\n" + unit * (level + 1) + "]"
            sep = "," + inner2
            width = len(o[0])
            if len(flat) >= _VEC_MIN and set(map(len, o)) == {width}:
                body = "[" + inner2 + _float_text(flat, width, sep, close + "," + inner + "[" + inner2) + close
            else:
                body = ("," + inner).join(["[" + inner2 + sep.join(map(float.__repr__, x)) + close for x in o])
                if "n" in body:
                    raise _Unusual
        else:
            body = ("," + inner).join([_indented(x, level + 1, unit) for x in o])
        return "[" + inner + body + "\n" + unit * level + "]"
    if t is dict:
        if not o:
            return "{}"
        items = []
        for k, v in o.items():
            if type(k) is not str:
                raise _Unusual
            items.append(_encode_str(k) + ": " + _indented(v, level + 1, unit))
        return "{" + inner + ("," + inner).join(items) + "\n" + unit * level + "}"
    raise _Unusual


# --- repr(float) of many floats at once (the landmarks: 1434 of a result's 1542 numbers) ------------
# float.__repr__ is the shortest text that reads back as the same double, the nearest to it among those
# (ties to the even digit). For float32 values it needs 16 or 17 digits, which CPython's dtoa finds by
# big-integer arithmetic (1.3 us a number here, 2 ms a result); this finds the same digits for all of them
# at once. For 1e-4 <= |d| < 1e16 (positional text) with p = 16 - floor(log10 |d|), N = |d| * 10^p lies
# in [1e16, 1e17) and is computed exactly as an integer Ni plus a fraction f (Dekker's product: both
# factors split into halves; the fraction has at most 47 bits, so f = lo - floor(lo) is exact too). The
# 17-digit rounding of N is always within half an ulp of d (hN, exact: a power of two times 10^p); k < 17
# digits are the rounding of N to a multiple of 10^(17-k), kept while it is within hN (on the boundary
# only for an even mantissa: the reader rounds ties to even). All comparisons are exact. Python's repr
# formats what is outside this (zero, tiny, huge, inf, nan, a power of two -- whose interval is lopsided
# --, N too close to 1e16 or 1e17, 9 or fewer digits). Tested against repr on millions of values.
_REPR: Optional[Dict[str, Any]] = None  # the tables, built at the first use (not at import)
_VEC_MIN = 512  # numbers from which the vectorised path is faster here (it costs ~0.4 ms + 0.5 us a number)
_CELL = 40  # bytes per number: sign, "0.000", 17 digits each with a possible point (a repr: at most 24)


def _repr_tables() -> Dict[str, Any]:
    global _REPR
    if _REPR is not None:
        return _REPR
    pow10 = 10.0 ** np.arange(21)  # exact doubles (10^p, p <= 22)
    c = pow10 * 134217729.0  # Veltkamp's split into 26-bit halves
    p10_hi = c - (c - pow10)
    # a number's cell: sign, "0.000", then 17 digits each followed by a possible point; per (sign, E + 4,
    # digits) the columns kept (the others become NUL, dropped with the unused separator bytes)
    keep = np.zeros((2, 20, 18, _CELL), np.uint8)
    for neg in (0, 1):
        for e in range(-4, 16):
            for k in range(1, 18):
                row = keep[neg, e + 4, k]
                row[0] = neg
                if e < 0:  # 0.000ddd
                    row[1:3] = 1
                    row[3:3 - e - 1] = 1
                    row[6:6 + 2 * k:2] = 1
                else:  # ddd.ddd with at least one digit after the point
                    row[6:6 + 2 * max(k, e + 2):2] = 1
                    row[7 + 2 * e] = 1
    template = np.zeros(_CELL, np.uint8)
    template[:6] = np.frombuffer(b"-0.000", np.uint8)
    template[7::2] = ord(".")
    t = {"pow10": pow10, "p10_hi": p10_hi, "p10_lo": pow10 - p10_hi, "keep": keep.reshape(-1, _CELL),
         "template": template, "lut3": np.array([list(b"%03d" % i) for i in range(1000)], np.uint8)}
    _REPR = t  # one assignment: a racing thread builds its own equal copy
    return t


def _float_text(values: List[float], width: int, sep: str, row_sep: str) -> str:
    """The reprs of ``values`` joined by ``sep``, by ``row_sep`` after every ``width``-th one instead:
    sep.join(map(float.__repr__, values)) for width = len(values). _Unusual for inf or nan."""
    t = _repr_tables()
    d = np.array(values, dtype=np.float64)
    n = len(d)
    a = np.abs(d)
    fast = (a >= 1e-4) & (a < 1e16) & ((a.view(np.uint64) & np.uint64((1 << 52) - 1)) != 0)
    a = np.where(fast, a, 1.5)  # the others are formatted by Python: keep the arithmetic finite
    e = np.floor(np.log10(a)).astype(np.intp)
    bits = a.view(np.uint64)
    p = 16 - e
    b, bh, bl = t["pow10"][p], t["p10_hi"][p], t["p10_lo"][p]
    c = a * 134217729.0
    ah = c - (c - a)
    hi = a * b
    lo = ((ah * bh - hi) + ah * bl + (a - ah) * bh) + (a - ah) * bl  # hi + lo == a * 10^p exactly (Dekker)
    fast &= (hi >= 1.00000001e16) & (hi < 9.9999999e16)  # else log10 was off by one, or N near a bound
    fl = np.floor(lo)
    f = lo - fl  # exact, in [0, 1)
    nh, nl = np.divmod(np.where(fast, hi, 1.5e16).astype(np.int64) + fl.astype(np.int64), 1000000000)
    odd = (nl & 1) == 1
    nh, nl = nh.astype(np.float64), nl.astype(np.float64)  # N = nh * 1e9 + nl + f, all exact
    hn = np.ldexp(b, ((bits >> np.uint64(52)).astype(np.intp) & 0x7FF) - 1076)  # half an ulp of |d| * 10^p
    # within the interval: dist <= hn for an even mantissa (the reader rounds a tie to even), else < hn
    hn = np.where((bits & np.uint64(1)) == 0, hn, np.nextafter(hn, 0.0))
    # 17 digits: N rounded to an integer (a tie to the even digit), always within hn. f is a multiple
    # of 2^-47, so f > 0.5 - 2^-54 is f >= 0.5
    low = nl + (f > np.where(odd, 0.49999999999999994, 0.5))  # N rounded, its last 9 digits
    # 16, 15 digits: N rounded to a multiple of P = 10, 100 (a tie to the even digit), kept while within
    # hn; 14 or fewer (0.5% of float32 values; 0.1, 104.25): Python. r + f and (P - r) - f are exact
    # where they can be <= hn (< 64).
    dropped = np.zeros(n, np.intp)
    ok = fast
    for P in (10.0, 100.0, 1000.0):
        q = np.floor(nl / P)  # exact: nl < 1e9 (a remainder leaves q + r/P >= 1/P from an integer)
        r = nl - q * P
        dd, du = r + f, (P - r) - f
        ok = ok & (np.minimum(dd, du) <= hn)
        if P == 1000.0:
            fast &= ~ok
            break
        up = du < dd
        tie = dd == du
        if tie.any():
            up |= tie & (q % 2 == 1)
        low = np.where(ok, nl - r + P * up, low)
        dropped += ok
    carry = low >= 1e9
    x = np.stack([nh + carry, low - 1e9 * carry], axis=1)  # 8 + 9 digits
    g0 = np.floor(x / 1e6)  # exact (as q)
    rem = x - g0 * 1e6
    g1 = np.floor(rem / 1e3)
    groups = np.stack([g0, g1, rem - g1 * 1e3], axis=2).astype(np.intp)  # [n, 2, 3] of 3 digits each
    seps = [sep.encode("ascii"), row_sep.encode("ascii")]
    w = _CELL + max(map(len, seps))
    out = np.zeros((n, w), np.uint8)  # a number's cell, then the separator after it
    cells = out[:, :_CELL]
    cells[:] = t["template"]
    cells[:, 6::2] = t["lut3"].take(groups, axis=0).reshape(n, 18)[:, 1:]
    code = (np.signbit(d) * 20 + np.where(fast, e, 0) + 4) * 18 + 17 - dropped
    cells *= t["keep"].take(code, axis=0)
    others = np.flatnonzero(~fast)
    if len(others):
        texts = [float.__repr__(values[i]) for i in others.tolist()]
        if any("n" in x for x in texts):  # inf or nan: json.dumps raises ValueError for them
            raise _Unusual
        block = "".join(x.ljust(_CELL, "\0") for x in texts).encode("ascii")
        cells[others] = np.frombuffer(block, np.uint8).reshape(-1, _CELL)
    out[:, _CELL:_CELL + len(seps[0])] = np.frombuffer(seps[0], np.uint8)
    ends = out[width - 1::width, _CELL:]
    ends[:] = 0
    ends[:, :len(seps[1])] = np.frombuffer(seps[1], np.uint8)
    out[-1, _CELL:] = 0
    out = out.reshape(-1)
    return out.take(np.flatnonzero(out)).tobytes().decode("ascii")  # take: 0.1 ms less than out[out != 0]


def validate_result(d: Dict[str, Any]) -> None:
    """Structural check of a result document (used by tests and by consumers that want to be strict)."""
    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ValueError(f"invalid cranio.result: {msg}")
    need(d.get("schema") == SCHEMA, f"schema is {d.get('schema')!r}")
    need(d.get("schema_version") == SCHEMA_VERSION, f"schema_version is {d.get('schema_version')!r}")
    need(isinstance(d.get("input"), str), "input must be a string")
    need(isinstance(d.get("faces"), list), "faces must be a list")
    if "error" in d:
        return
    need(isinstance(d.get("bundle"), dict) and {"name", "version"} <= set(d["bundle"]), "bundle name/version")
    if d.get("input_type", "image") == "image":
        need(isinstance(d.get("image_size"), list) and len(d["image_size"]) == 2, "image_size must be [W, H]")
    for i, f in enumerate(d["faces"]):
        w = f"faces[{i}]"
        if d.get("input_type", "image") == "image":
            need(len(f.get("box", [])) == 4, f"{w}.box must have 4 numbers")
            need(isinstance(f.get("score"), float), f"{w}.score")
            need(len(f.get("keypoints", [])) == 6 and all(len(k) == 2 for k in f["keypoints"]), f"{w}.keypoints")
            need(len(f.get("landmarks", [])) in (468, 478) and all(len(p) == 3 for p in f["landmarks"]),
                 f"{w}.landmarks must have 468 or 478 rows of 3")
            if len(f["landmarks"]) == 478 or "iris" in f:
                iris = f.get("iris")
                need(isinstance(iris, dict) and set(iris) == {"right", "left"}
                     and all(isinstance(v, list) and len(v) == 3 for v in iris.values()),
                     f"{w}.iris must be {{right: [x, y, radius], left: [x, y, radius]}} with 478 landmarks")
            need(isinstance(f.get("presence"), float), f"{w}.presence")
        # face_params and skull_coeffs are omitted when the predictor skipped those stages (landmarks only:
        # neither; face fit without skull: no skull_coeffs), never the face fit without the landmarks' face
        need("face_params" in f or "skull_coeffs" not in f, f"{w}: skull_coeffs without face_params")
        need(d.get("input_type", "image") == "image" or "face_params" in f, f"{w}.face_params (scan input)")
        if "face_params" in f:
            fp = f["face_params"]
            for k, n in (("jaw", 1), ("rotation", 3), ("translation", 3), ("scale", 1)):
                need(len(fp.get(k, [])) == n, f"{w}.face_params.{k} must have {n} numbers")
            need(isinstance(fp.get("shape"), list) and isinstance(fp.get("expression"), list),
                 f"{w}.face_params shape/expression")
        if "skull_coeffs" in f:
            need(len(f["skull_coeffs"]) == 50, f"{w}.skull_coeffs must have 50 numbers")
        if "skull_sd_mm" in f:
            v = f["skull_sd_mm"]  # JavaScript writes a whole number without ".0"
            need(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0, f"{w}.skull_sd_mm must be a number >= 0")
        need(isinstance(f.get("outputs"), dict), f"{w}.outputs must be an object")
