"""Shared by the several-photos tests (test_person_bundle.py, test_joint_fit_cpp.py, test_java_binding.py): the
real photo set of one person plus a stranger and a gross misfit, and the person documents' comparison rule."""
from __future__ import annotations

from pathlib import Path

import pytest

PHOTOS = Path(__file__).resolve().parent / "fixtures" / "photos"


def write_person_photos(folder: Path) -> list:
    """The sample photo, its mirror, the cameraman (kept: on real faces another person's view is about as far
    as one's own, benchmarks/results/person_real_views.md) and the sample stretched 1.6x wide (rejected: d2
    about 4900 > the threshold), as PNGs in ``folder``."""
    import cv2

    a = cv2.imread(str(PHOTOS / "astronaut.png"))
    paths = []
    for name, im in (("a.png", a), ("mirror.png", a[:, ::-1]), ("camera.png", cv2.imread(str(PHOTOS / "camera.png"))),
                     ("stretched.png", cv2.resize(a, None, fx=1.6, fy=1.0))):
        cv2.imwrite(str(folder / name), im)
        paths.append(folder / name)
    return paths


def assert_close_docs(a, b, path=""):
    """JSON documents equal in structure, strings and booleans; numbers within the contract's tolerance
    (docs/contract.md "Several photos": rel 1e-6, abs 1e-5)."""
    if isinstance(a, dict):
        assert list(a) == list(b), (path, list(a), list(b))
        for k in a:
            assert_close_docs(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close_docs(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-5), (path, a, b)
    else:
        assert a == b, (path, a, b)
