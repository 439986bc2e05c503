"""Craniometric measurements: definitions on the template, sampling from Howells and DCP 2.0.

A measurement is the straight distance between two landmark vertices of the template topology
(corresponding points), so it can be read off any skull of the population. Howells' "maximum"
measurements (GOL, XCB, ZYB) are the distances between the template's glabella/opisthocranion,
euryon and zygion vertices; on a deformed skull the true maximum may lie a little off those
vertices (validate.py reports both).

Sampling, per subject of sex s:

* cranium (Howells, all populations pooled): z ~ N(0, R_w) with R_w the pooled within-group
  correlation of the 57 complete variables restricted to the ones used here; value =
  mean_s + sd_s * z, sd_s the sex-specific SD over all crania (so between-population spread is
  included). Draws are truncated at |z| <= 3 (redrawn).
* mandible (DCP 2.0, sexes pooled, no sex or correlation data available): relative targets,
  value = template_value * (1 + cv * z_m), cv = DCP sd / DCP mean, with
  z_m = rho * z_ref + sqrt(1 - rho^2) * e, z_ref the subject's standardized (sex-pooled)
  bizygomatic breadth or upper facial height. rho (stated assumptions, not data):
  bigonial breadth ~ ZYB 0.6, ramus height ~ NPH 0.4, chin height ~ NPH 0.4. Relative rather than
  absolute because the mandible must keep its condyles in the cranium's fossae; bicondylar
  breadth is not imposed at all (it follows the cranium's warp) and is reported in validation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sources import dcp_mandible, howells_summary

# code: (landmark a, landmark b, source)
CRANIAL = {
    "GOL": ("glabella", "opisthocranion"),
    "NOL": ("nasion", "opisthocranion"),
    "BNL": ("basion", "nasion"),
    "BBH": ("basion", "bregma"),
    "XCB": ("euryon_L", "euryon_R"),
    "ZYB": ("zygion_L", "zygion_R"),
    "ASB": ("asterion_L", "asterion_R"),
    "BPL": ("basion", "prosthion"),
    "NPH": ("nasion", "prosthion"),
    "NLH": ("nasion", "nasospinale"),
    "NLB": ("alare_L", "alare_R"),
    "MAB": ("ectomolare_L", "ectomolare_R"),
    "OBB": ("dacryon_L", "ectoconchion_L"),
    "DKB": ("dacryon_L", "dacryon_R"),
    "EKB": ("ectoconchion_L", "ectoconchion_R"),
    "FMB": ("frontomalare_L", "frontomalare_R"),
    "ZMB": ("zygomaxillare_L", "zygomaxillare_R"),
    "FRC": ("nasion", "bregma"),
    "PAC": ("bregma", "lambda"),
    "OCC": ("lambda", "opisthion"),
    "FOL": ("basion", "opisthion"),
}
# OBB is Howells' left orbit; the same target is imposed on the right orbit to keep symmetry.
MIRRORED = {"OBB_R": ("OBB", ("dacryon_R", "ectoconchion_R"))}
# DCP code: (landmark a, landmark b, reference Howells variable, assumed correlation rho)
MANDIBULAR = {
    "BIGON BR": ("gonion_L", "gonion_R", "ZYB", 0.6),
    "XRHT": ("gonion_L", "condylion_L", "NPH", 0.4),
    "CHIN HT": ("infradentale", "gnathion", "NPH", 0.4),
}
MANDIBULAR_MIRRORED = {"XRHT_R": ("XRHT", ("gonion_R", "condylion_R"))}
TRUNCATE_Z = 3.0


@dataclass
class MeasurementSet:
    names: list[str]                  # sampled measurement names (cranial codes, then DCP codes)
    pairs: list[tuple[str, str]]      # landmark pair of each constrained distance
    target_index: list[int]           # constrained distance k matches sampled measurement target_index[k]


def measurement_set() -> MeasurementSet:
    names = list(CRANIAL) + list(MANDIBULAR)
    pairs, tix = [], []
    for i, n in enumerate(names):
        pairs.append(CRANIAL[n] if n in CRANIAL else MANDIBULAR[n][:2])
        tix.append(i)
    for src, pair in list(MIRRORED.values()) + list(MANDIBULAR_MIRRORED.values()):
        pairs.append(pair)
        tix.append(names.index(src))
    return MeasurementSet(names, pairs, tix)


def howells_stats(codes, sex: str) -> tuple[np.ndarray, np.ndarray]:
    m = howells_summary()["measurements"]
    mean = np.array([m[c]["summary"]["all_populations"][sex]["mean"] for c in codes])
    sd = np.array([m[c]["summary"]["all_populations"][sex]["sd"] for c in codes])
    return mean, sd


def howells_correlation(codes) -> np.ndarray:
    c = howells_summary()["correlation"]
    idx = [c["variables"].index(k) for k in codes]
    R = np.asarray(c["matrix"], np.float64)[np.ix_(idx, idx)]
    if not np.allclose(R, R.T) or np.linalg.eigvalsh(R).min() <= 0:
        raise ValueError("craniometrics/summary.json: correlation block is not symmetric positive definite")
    return R


def dcp_stats(code: str) -> tuple[float, float]:
    m = dcp_mandible()["measurements"][code]
    return float(m["mean"]), float(m["sd"])


def template_distances(vertices: np.ndarray, lm_index: dict[str, int], pairs) -> np.ndarray:
    """Distances [.., P] between landmark vertex pairs of skull(s) vertices [.., V, 3]."""
    a = np.array([lm_index[p[0]] for p in pairs])
    b = np.array([lm_index[p[1]] for p in pairs])
    return np.linalg.norm(vertices[..., a, :] - vertices[..., b, :], axis=-1)


def _truncated_normal(rng: np.random.Generator, R: np.ndarray, n: int) -> np.ndarray:
    L = np.linalg.cholesky(R)
    out = np.empty((n, len(R)))
    filled = 0
    while filled < n:
        z = rng.standard_normal((2 * (n - filled) + 8, len(R))) @ L.T
        z = z[np.all(np.abs(z) <= TRUNCATE_Z, axis=1)][: n - filled]
        out[filled:filled + len(z)] = z
        filled += len(z)
    return out


def sample_measurements(rng: np.random.Generator, sex: np.ndarray, template_vertices: np.ndarray,
                        lm_index: dict[str, int]) -> np.ndarray:
    """Target measurement values [S, M] (mm) in measurement_set().names order."""
    sex = np.asarray(sex).astype(bool)
    codes = list(CRANIAL)
    R = howells_correlation(codes)
    z = _truncated_normal(rng, R, len(sex))
    out = np.empty((len(sex), len(codes) + len(MANDIBULAR)))
    for s, key in ((True, "male"), (False, "female")):
        mean, sd = howells_stats(codes, key)
        out[sex == s, :len(codes)] = mean + sd * z[sex == s]
    # sex-pooled standardisation of the reference variables (equal-weight mixture of the sexes)
    tvals = template_distances(template_vertices, lm_index, [MANDIBULAR[c][:2] for c in MANDIBULAR])
    for j, (code, (_, _, ref, rho)) in enumerate(MANDIBULAR.items()):
        mm, sm = howells_stats([ref], "male")
        mf, sf = howells_stats([ref], "female")
        pm = 0.5 * (mm + mf)
        psd = np.sqrt(0.5 * (sm**2 + sf**2) + 0.25 * (mm - mf) ** 2)
        zr = (out[:, codes.index(ref)] - pm) / psd
        e = rng.standard_normal(len(sex))
        zm = np.clip(rho * zr + np.sqrt(1 - rho**2) * e, -TRUNCATE_Z, TRUNCATE_Z)
        mean, sd = dcp_stats(code)
        out[:, len(codes) + j] = tvals[j] * (1.0 + (sd / mean) * zm)
    return out
