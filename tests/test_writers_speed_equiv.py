"""The fast paths of the output writers give the bytes of their slow references (issue #13: `cranio predict
DIR` per photo). result_json's vectorised float text must be float.__repr__ exactly (the shortest text
that reads back, ties to the even digit), so results keep json.dumps' text; the mesh writers' cached
per-topology pieces must give the files the uncached writer gives."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cranio import result_json as rj


def _edge_values():
    v = [5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 1e-4, 9.999999999999999e-05, 1e16,
         9999999999999998.0, 1e16 - 2, 0.5, 2.0, 1024.0, 3.0, 1e-3, 0.1, 0.2, 0.3, 1 / 3, 2 / 3, 123456789.123, 1e15,
         1e15 + 0.125, 4503599627370497.0, 9007199254740993.0, 1.00000001, 0.99999999, 104.25, 300.0,
         633.6079711914062, 152.46859741210938, 1.0433883666992188]  # the last three: 17-digit ties
    v += [math.nextafter(x, math.inf) for x in v] + [math.nextafter(x, -math.inf) for x in v]
    for e in range(-6, 18):  # around powers of ten, where log10 and the [1e16, 1e17) scaling are off by one
        v += [10.0 ** e * (1 + i * 1e-17) for i in range(-20, 21)] + [10.0 ** e * (1 + i * 1e-9) for i in range(-5, 6)]
    v += [0.0] + [-x for x in v]
    return v


def _random_values(n=150_000):
    rng = np.random.default_rng(13)
    yield "float32, landmark-like", (rng.standard_normal(n) * 300).astype(np.float32)
    yield "float32, 1e-5..1e17", (rng.standard_normal(n) * 10.0 ** rng.integers(-5, 17, n)).astype(np.float32)
    yield "float64, 1e-5..1e17", rng.standard_normal(n) * 10.0 ** rng.integers(-5, 17, n)
    yield "float32 bit patterns", rng.integers(0, 2 ** 32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)
    yield "float64 bit patterns", rng.integers(0, 2 ** 64, n, dtype=np.uint64).view(np.float64)
    yield "powers of two and neighbours", np.ldexp(1.0, rng.integers(-30, 60, n // 10)) * (1 + rng.integers(-8, 8, n // 10) * 2.0 ** -52)
    yield "short decimals", np.array([round(x, int(k)) for x, k in zip(rng.standard_normal(n // 10) * 1000, rng.integers(0, 12, n // 10))])
    yield "integers", rng.integers(-10 ** 6, 10 ** 6, n // 10).astype(np.float64)


@pytest.mark.parametrize("name,values", [("edge cases", np.array(_edge_values())), *_random_values()],
                         ids=lambda x: x if isinstance(x, str) else "")
def test_float_text_is_float_repr(name, values):
    vals = [float(x) for x in values if math.isfinite(x)]
    got = rj._float_text(vals, len(vals), "|", "").split("|")
    want = list(map(float.__repr__, vals))
    bad = [(v, g, w) for v, g, w in zip(vals, got, want) if g != w]
    assert len(got) == len(want) and not bad, f"{name}: {len(bad)} differ, e.g. {bad[:3]}"


def test_float_text_rows_separators_and_non_finite():
    rows = (np.random.default_rng(1).standard_normal((478, 3)) * 200).astype(np.float32).tolist()
    rows[7][1] = 1e-7  # Python formats this one (exponent)
    rows[9][0] = -0.0
    doc = {"landmarks": rows, "v": [x for r in rows for x in r][:600], "small": rows[:20], "ragged": rows[:300] + [[1.0]]}
    for indent in (1, 2, 0):
        assert rj.dumps(doc, indent) == json.dumps(doc, indent=indent)
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="Out of range float"):
            rj.dumps({"landmarks": rows[:300] + [[bad, 0.5, 1.5]]}, 1)
