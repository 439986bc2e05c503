"""Synthetic paired face-skull population built from the template and published statistics.

Per subject (all draws from one numpy Generator seeded by ``seed``; the subject order is fixed, so a
population is a pure function of (template, S, seed)):

1. sex ~ Bernoulli(0.5); craniometric targets (craniometrics.sample_measurements).
2. Non-metric variation: a smooth random displacement field n(x) = sum_c g_c(x) a_c, with Gaussian
   bumps g_c (sigma 35 mm) at 24 farthest-point centres on the template and a_c ~ N(0, 1.2^2 I)
   mm: low-amplitude shape variation (including mild asymmetry) that the measurements do not fix.
3. Landmark targets: Q = P + n(P) + D for the template landmarks P, with D minimising
   sum_k (|Q_a - Q_b| - t_k)^2 + lam * tr(D' B D) + mu |D|^2 over all measurement pairs (B: the
   thin-plate bending-energy matrix of P): the smoothest landmark motion that meets the targets.
4. Skull: x' = x + n(x) + TPS(x; P -> D) (3-D biharmonic thin-plate spline, kernel r), so each
   landmark vertex lands exactly on Q, then a rigid move into the head frame from the skull's own
   porions and left orbitale (contract.md). Distances are rigid-invariant, so every constrained
   measurement equals its target up to the optimiser's residual (tolerance MEASUREMENT_TOL_MM).
5. Skin: skin.place_faces (soft-tissue thickness tables, body-fat factor, own variation of nose tip,
   lips and eyelids).

Randomness: sex and splits come from default_rng(seed); subjects are made in chunks of 250, chunk i
from its own stream default_rng([seed, i]), so the result does not depend on the number of worker
processes. Splits: subject i goes to train/val/test by its position in a fixed permutation of
range(S) drawn from default_rng(seed) (70/15/15).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .craniometrics import measurement_set, sample_measurements, template_distances
from .template import Template, head_frame

MEASUREMENT_TOL_MM = 0.5       # every constrained measurement of every subject is within this
REJECT_MM = 0.4                # a draw left further than this from its targets is redrawn
NONMETRIC_CENTRES = 24
NONMETRIC_SIGMA_MM = 35.0
NONMETRIC_AMPLITUDE_MM = 1.2
SPLIT_FRACTIONS = (0.70, 0.15, 0.15)
BENDING_WEIGHT = 0.005
RIDGE_WEIGHT = 1e-4


@dataclass
class Population:
    skull_vertices: np.ndarray   # float32 [S,V,3] head frame, jaw closed
    face_vertices: np.ndarray    # float32 [S,468,3] head frame
    sex: np.ndarray              # uint8 [S] 1 male 0 female
    split: np.ndarray            # uint8 [S] 0 train 1 val 2 test
    measurement_names: np.ndarray
    measurements_drawn: np.ndarray     # float32 [S,M]
    measurements_achieved: np.ndarray  # float32 [S,M]
    fat_factor: np.ndarray       # float32 [S] body-fat factor (standard normal)
    thickness_names: np.ndarray
    thickness_drawn: np.ndarray  # float32 [S,T] drawn soft-tissue thickness per table landmark
    seed: int
    redrawn: int = 0             # measurement draws rejected as geometrically infeasible


def tps_operator(P: np.ndarray, X: np.ndarray):
    """Matrices of the 3-D thin-plate spline with kernel U(r) = r through control points P [K,3].

    Returns (M [N,K], B [K,K]): displacements at X [N,3] = M @ D for landmark displacements D [K,3]
    (exact at the control points), and the bending-energy matrix B (tr(D' B D) >= 0, zero for affine D).
    """
    P = np.asarray(P, np.float64)
    K = len(P)
    U = np.linalg.norm(P[:, None] - P[None], axis=-1)
    A = np.concatenate([np.ones((K, 1)), P], 1)
    L = np.zeros((K + 4, K + 4))
    L[:K, :K] = U
    L[:K, K:] = A
    L[K:, :K] = A.T
    Linv = np.linalg.inv(L)
    UX = np.linalg.norm(np.asarray(X, np.float64)[:, None] - P[None], axis=-1)
    AX = np.concatenate([np.ones((len(X), 1)), X], 1)
    M = np.concatenate([UX, AX], 1) @ Linv[:, :K]
    # U(r) = r is conditionally negative definite, so the bending energy is -tr(D' Linv_KK D).
    B = -Linv[:K, :K]
    B = 0.5 * (B + B.T)
    return M, B


def _farthest_points(X: np.ndarray, k: int) -> np.ndarray:
    idx = [int(np.argmax(X[:, 1]))]
    d = np.linalg.norm(X - X[idx[0]], axis=1)
    for _ in range(k - 1):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(X - X[idx[-1]], axis=1))
    return np.asarray(idx)


class SkullSampler:
    """Deforms the template to sampled craniometric targets (steps 2-4 of the module docstring)."""

    def __init__(self, template: Template):
        self.t = template
        self.lm = template.lm_index()
        X = template.vertices.astype(np.float64)
        # control points: unique landmark vertices
        self.ctrl = np.unique(np.asarray(list(self.lm.values())))
        self.ctrl_pos = {v: i for i, v in enumerate(self.ctrl)}
        self.M, self.B = tps_operator(X[self.ctrl], X)
        ms = measurement_set()
        self.ms = ms
        self.pair_a = np.array([self.ctrl_pos[self.lm[a]] for a, _ in ms.pairs])
        self.pair_b = np.array([self.ctrl_pos[self.lm[b]] for _, b in ms.pairs])
        c = _farthest_points(X, NONMETRIC_CENTRES)
        G = np.exp(-0.5 * (np.linalg.norm(X[:, None] - X[c][None], axis=-1) / NONMETRIC_SIGMA_MM) ** 2)
        self.G = G                                   # [V,C]
        self.redraws = 0

    def solve_landmarks(self, base: np.ndarray, targets: np.ndarray, iters: int = 300,
                        init: np.ndarray | None = None) -> np.ndarray:
        """D [S,K,3] for landmark base positions [S,K,3] and per-pair targets [S,P] (torch L-BFGS)."""
        import torch

        base_t = torch.as_tensor(base, dtype=torch.float64)
        tgt = torch.as_tensor(targets, dtype=torch.float64)
        B = torch.as_tensor(self.B, dtype=torch.float64)
        ia = torch.as_tensor(self.pair_a)
        ib = torch.as_tensor(self.pair_b)
        D = (torch.zeros_like(base_t) if init is None else torch.as_tensor(init, dtype=torch.float64)).requires_grad_(True)
        opt = torch.optim.LBFGS([D], lr=1.0, max_iter=iters, tolerance_grad=1e-10, tolerance_change=1e-14,
                                history_size=20, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            Q = base_t + D
            d = torch.linalg.norm(Q[:, ia] - Q[:, ib], dim=-1)
            bend = torch.einsum("ski,kl,sli->", D, B, D)
            loss = ((d - tgt) ** 2).sum() + BENDING_WEIGHT * bend + RIDGE_WEIGHT * (D ** 2).sum()
            loss.backward()
            return loss

        for _ in range(3):
            opt.step(closure)
        return D.detach().numpy()

    def sample(self, rng: np.random.Generator, sex: np.ndarray):
        """(skulls float32 [S,V,3] head frame, drawn [S,M], achieved [S,M])."""
        S = len(sex)
        drawn = sample_measurements(rng, sex, self.t.vertices, self.lm)
        A = rng.standard_normal((S, self.G.shape[1], 3)) * NONMETRIC_AMPLITUDE_MM
        X = self.t.vertices.astype(np.float64)
        nP = np.einsum("kc,scj->skj", self.G[self.ctrl], A)
        base = X[self.ctrl][None] + nP
        targets = drawn[:, self.ms.target_index]
        D = self.solve_landmarks(base, targets)
        # L-BFGS on the summed objective can leave a few subjects short of convergence: re-solve
        # those alone (warm start) until every residual is small
        for _ in range(4):
            Q = base + D
            res = np.abs(np.linalg.norm(Q[:, self.pair_a] - Q[:, self.pair_b], axis=-1) - targets).max(1)
            slow = np.nonzero(res > 0.2 * MEASUREMENT_TOL_MM)[0]
            if len(slow) == 0:
                break
            D[slow] = self.solve_landmarks(base[slow], targets[slow], init=D[slow])
        # A few draws are geometrically infeasible for this landmark configuration (e.g. EKB longer
        # than DKB + 2 OBB allows): redraw those subjects' measurements (rejection sampling; the
        # number of redraws is returned and reported).
        redraws = 0
        for _ in range(5):
            Q = base + D
            res = np.abs(np.linalg.norm(Q[:, self.pair_a] - Q[:, self.pair_b], axis=-1) - targets).max(1)
            bad = np.nonzero(res > REJECT_MM)[0]
            if len(bad) == 0:
                break
            redraws += len(bad)
            drawn[bad] = sample_measurements(rng, sex[bad], self.t.vertices, self.lm)
            targets[bad] = drawn[bad][:, self.ms.target_index]
            D[bad] = self.solve_landmarks(base[bad], targets[bad])
        self.redraws += redraws
        skulls = np.empty((S, len(X), 3), np.float32)
        for s in range(S):
            x = X + self.G @ A[s] + self.M @ D[s]
            skulls[s] = self._to_head_frame(x)
        achieved = self.measure(skulls)
        return skulls, drawn, achieved

    def _to_head_frame(self, x: np.ndarray) -> np.ndarray:
        R, o = head_frame(x[self.lm["porion_R"]], x[self.lm["porion_L"]], x[self.lm["orbitale_L"]])
        return ((x - o) @ R.T).astype(np.float32)

    def measure(self, skulls: np.ndarray) -> np.ndarray:
        """Sampled measurements [S,M] read off skulls (first pair of each measurement)."""
        pairs = [self.ms.pairs[self.ms.target_index.index(i)] for i in range(len(self.ms.names))]
        return template_distances(skulls.astype(np.float64), self.lm, pairs)


def split_assignment(rng: np.random.Generator, n: int) -> np.ndarray:
    perm = rng.permutation(n)
    n_train = int(round(SPLIT_FRACTIONS[0] * n))
    n_val = int(round(SPLIT_FRACTIONS[1] * n))
    split = np.empty(n, np.uint8)
    split[perm[:n_train]] = 0
    split[perm[n_train:n_train + n_val]] = 1
    split[perm[n_train + n_val:]] = 2
    return split


_WORKER = {}


def _chunk_worker(args):
    """Generate one chunk of subjects with its own random stream (seed, chunk index)."""
    template, seed, index, sex = args
    import torch

    torch.set_num_threads(1)
    if "sampler" not in _WORKER or _WORKER.get("template") is not template:
        from .skin import SkinModel

        _WORKER.update(template=template, sampler=SkullSampler(template), skin=SkinModel(template))
    sampler, skin = _WORKER["sampler"], _WORKER["skin"]
    rng = np.random.default_rng([seed, index])
    before = sampler.redraws
    sk, dr, ac = sampler.sample(rng, sex)
    fc, ff, th = skin.place(rng, sk, sex)
    return sk, dr, ac, fc.astype(np.float32), ff, th, sampler.redraws - before, sampler.ms.names, skin.table_names


def _save_chunk(path: Path, r: tuple) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{f"r{k}": np.asarray(v) for k, v in enumerate(r)})
    os.replace(tmp, path)          # a killed build leaves no half-written chunk behind


def _load_chunk(path: Path) -> tuple:
    with np.load(path, allow_pickle=False) as z:
        r = [z[f"r{k}"] for k in range(9)]
    r[6] = int(r[6])
    return tuple(r)


def _indexed_chunk_worker(args):
    return args[2], _chunk_worker(args)


def generate_population(template: Template, n_subjects: int, seed: int, chunk: int = 250,
                        progress: bool = False, workers: int = 1, chunk_cache: Path | None = None,
                        cache_key: str = "") -> Population:
    """Population of n_subjects; a pure function of (template, n_subjects, seed, chunk).

    Subjects are made in chunks of `chunk`, chunk i from the random stream (seed, i), so `workers`
    processes give the same result as one. With `chunk_cache`, each finished chunk is kept there
    (named by `cache_key`, which must identify the template, sources and code), so an interrupted
    build resumes where it stopped: the 2,000-subject population takes hours on 2 cores.
    """
    if n_subjects < 1:
        raise ValueError(f"n_subjects must be >= 1, got {n_subjects}")
    rng = np.random.default_rng(seed)
    sex = (rng.random(n_subjects) < 0.5).astype(np.uint8)
    split = split_assignment(rng, n_subjects)
    jobs = [(template, seed, i, sex[start:start + chunk]) for i, start in enumerate(range(0, n_subjects, chunk))]
    paths = [None if chunk_cache is None else Path(chunk_cache) / f"population_{cache_key}_{i:04d}.npz"
             for i in range(len(jobs))]
    done = {i: _load_chunk(p) for i, p in enumerate(paths) if p is not None and p.is_file()}
    todo = [j for i, j in enumerate(jobs) if i not in done]

    def finished(r):
        i = r[0]
        done[i] = r[1]
        if paths[i] is not None:
            paths[i].parent.mkdir(parents=True, exist_ok=True)
            _save_chunk(paths[i], r[1])
        if progress:
            print(f"population: {sum(len(x[0]) for x in done.values())}/{n_subjects} subjects", flush=True)

    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(workers) as pool:
            for r in pool.imap_unordered(_indexed_chunk_worker, todo):
                finished(r)
    else:
        for job in todo:
            finished(_indexed_chunk_worker(job))
    results = [done[i] for i in range(len(jobs))]
    cat = lambda k: np.concatenate([r[k] for r in results])  # noqa: E731
    return Population(cat(0).astype(np.float32), cat(3).astype(np.float32), sex, split,
                      np.asarray(results[0][7]), cat(1).astype(np.float32), cat(2).astype(np.float32),
                      cat(4).astype(np.float32), np.asarray(results[0][8]), cat(5).astype(np.float32), int(seed),
                      int(sum(r[6] for r in results)))


def save_population(path: Path, pop: Population) -> None:
    from .sources import BODYPARTS3D_CREDIT, BODYPARTS3D_LICENSE

    np.savez(path, skull_vertices=pop.skull_vertices, face_vertices=pop.face_vertices, sex=pop.sex,
             split=pop.split, measurement_names=pop.measurement_names,
             measurements_drawn=pop.measurements_drawn, measurements_achieved=pop.measurements_achieved,
             fat_factor=pop.fat_factor, thickness_names=pop.thickness_names,
             thickness_drawn=pop.thickness_drawn, seed=np.int64(pop.seed), redrawn=np.int64(pop.redrawn),
             license=np.asarray(BODYPARTS3D_LICENSE), credit=np.asarray(BODYPARTS3D_CREDIT),
             note=np.asarray("synthetic reference population from one real skull (BodyParts3D) and "
                             "published statistics; not clinical data"))


def load_population(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: population not built (python -m cranio_export.anatomy.build)")
    z = np.load(path, allow_pickle=False)
    return {k: z[k] for k in z.files}
