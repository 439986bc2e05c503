"""The JSON result document (schema ``cranio.result``, version 1; docs/result_schema.md)."""
from __future__ import annotations

import json
from typing import Any, Dict, List, Optional, Sequence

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
        if types == _FLOAT:  # vectors of numbers, most of a result: one join
            body = ("," + inner).join(map(float.__repr__, o))
            if "n" in body:
                raise _Unusual
        elif types == _LIST and all(set(map(type, x)) == _FLOAT for x in o):  # landmarks: rows of numbers
            inner2 = inner + unit
            close = "\n" + unit * (level + 1) + "]"
            sep = "," + inner2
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
