"""Triangle meshes: the predicted skull (with part labels) and scan input.

Writers: Wavefront .obj (one ``o`` group per part, ``vn`` vertex normals), binary little-endian .ply
(per-vertex normals ``nx ny nz`` and ``part``), binary .stl, and glTF 2.0 binary .glb (one node per
part, vertex normals; positions stay in mm in the buffer, the root node scales by 0.001 because glTF's
unit is the metre). Each part of the skull is a closed, outward-wound surface, so every format's
normals point out of the bone and ``save_parts`` writes closed meshes. Readers: .obj, .ply
(ascii / binary) and .stl (ascii / binary) for face scans. numpy only.
"""
from __future__ import annotations

import dataclasses
import json
import os
import struct
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np

from .errors import ScanError

FORMATS = ("obj", "ply", "stl", "glb")
#: display colours per part (RGB 0..1): bone, a slightly darker mandible, ivory teeth
PART_COLOURS = {"cranium": (0.91, 0.87, 0.78), "mandible": (0.84, 0.78, 0.66),
                "upper_teeth": (1.0, 1.0, 0.94), "lower_teeth": (0.97, 0.97, 0.88)}


@dataclasses.dataclass
class Mesh:
    """vertices float32 [V, 3] (mm, head frame unless stated), faces uint32 [F, 3], parts uint8 [V];
    sd_mm: optional float32 [V] per-vertex SD (mm, per axis) of a predicted skull, written by .ply/.glb."""

    vertices: np.ndarray
    faces: np.ndarray
    parts: Optional[np.ndarray] = None
    part_names: Sequence[str] = ()
    sd_mm: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.uint32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"mesh vertices must be [V, 3], got {list(self.vertices.shape)}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"mesh faces must be [F, 3], got {list(self.faces.shape)}")
        if self.faces.size and int(self.faces.max()) >= len(self.vertices):
            raise ValueError(f"mesh face index {int(self.faces.max())} out of range for {len(self.vertices)} vertices")
        if self.parts is not None:
            self.parts = np.ascontiguousarray(self.parts, dtype=np.uint8)
            if self.parts.shape != (len(self.vertices),):
                raise ValueError(f"mesh parts must be [V], got {list(self.parts.shape)}")
        self.part_names = tuple(self.part_names)
        if self.sd_mm is not None:
            self.sd_mm = np.ascontiguousarray(self.sd_mm, dtype=np.float32)
            if self.sd_mm.shape != (len(self.vertices),):
                raise ValueError(f"mesh sd_mm must be [V], got {list(self.sd_mm.shape)}")

    def __repr__(self) -> str:
        return f"Mesh({len(self.vertices)} vertices, {len(self.faces)} faces, parts={list(self.part_names)})"

    # -- parts -----------------------------------------------------------------------------------
    def face_parts(self) -> np.ndarray:
        """Part label of each triangle (that of its first vertex; parts are separate components)."""
        if self.parts is None:
            return np.zeros(len(self.faces), np.uint8)
        return self.parts[self.faces[:, 0]] if len(self.faces) else np.zeros(0, np.uint8)

    def part(self, which: Union[int, str]) -> "Mesh":
        """The sub-mesh of one part (by index or name), vertices re-indexed compactly."""
        if self.parts is None:
            raise ValueError("mesh has no part labels")
        idx = self.part_names.index(which) if isinstance(which, str) else int(which)
        if not 0 <= idx < max(len(self.part_names), int(self.parts.max(initial=0)) + 1):
            raise ValueError(f"no part {which!r} (parts: {list(self.part_names)})")
        faces = self.faces[self.face_parts() == idx]
        used = np.unique(faces) if faces.size else np.zeros(0, np.int64)
        remap = np.full(len(self.vertices), -1, np.int64)
        remap[used] = np.arange(len(used))
        # keep the full part_names so the sub-mesh's labels still mean the same parts
        return Mesh(self.vertices[used], remap[faces].astype(np.uint32), self.parts[used], self.part_names,
                    None if self.sd_mm is None else self.sd_mm[used])

    def split_parts(self) -> Dict[str, "Mesh"]:
        """{part name: sub-mesh} for every part that has triangles."""
        out = {}
        labels = self.face_parts()
        for i, name in enumerate(self.part_names):
            if np.any(labels == i):
                out[name] = self.part(i)
        return out

    # -- output ----------------------------------------------------------------------------------
    def save(self, path: Union[str, os.PathLike], fmt: Optional[str] = None) -> Path:
        """Write by extension (.obj, .ply, .stl, .glb) or explicit ``fmt``. Returns the path."""
        p = Path(path)
        fmt = (fmt or p.suffix.lstrip(".")).lower()
        if fmt not in FORMATS:
            raise ValueError(f"{p}: unknown mesh format {fmt!r} (use one of {', '.join(FORMATS)})")
        data = {"obj": to_obj, "ply": to_ply, "stl": to_stl, "glb": to_glb}[fmt](self)
        from .fsio import write_file
        # a fresh O_EXCL|O_NOFOLLOW temporary, then a rename: never half-written, never through a symlink
        write_file(p, data)
        return p

    def save_parts(self, stem: Union[str, os.PathLike], fmt: str) -> Dict[str, Path]:
        """Write one file per part: ``<stem>.<part>.<fmt>``. Returns {part: path}."""
        stem = Path(stem)
        return {name: m.save(stem.with_name(f"{stem.name}.{name}.{fmt}"), fmt)
                for name, m in self.split_parts().items()}

    def to_bytes(self, fmt: str) -> bytes:
        fmt = fmt.lower()
        if fmt not in FORMATS:
            raise ValueError(f"unknown mesh format {fmt!r} (use one of {', '.join(FORMATS)})")
        return {"obj": to_obj, "ply": to_ply, "stl": to_stl, "glb": to_glb}[fmt](self)


# -- writers -------------------------------------------------------------------------------------

def _groups(mesh: Mesh):
    """(name, face indices) per part with triangles, or one unnamed group."""
    if mesh.parts is None or not mesh.part_names:
        return [("skull", np.arange(len(mesh.faces)))]
    labels = mesh.face_parts()
    out = []
    for i, name in enumerate(mesh.part_names):
        sel = np.nonzero(labels == i)[0]
        if len(sel):
            out.append((name, sel))
    return out


def to_obj(mesh: Mesh) -> bytes:
    # Numbers as '%.9g' (round-trips float32 exactly and is correctly rounded, like the C++ writer's
    # printf-equivalent to_chars), the vertex and normal blocks by _fmt_rows (the same bytes as
    # Python's %-format, 2x faster), the face block cached per topology.
    out = [b"# cranio skull mesh, millimetres, head frame (+x subject's left, +y up, +z anterior)\n"]
    v = mesh.vertices
    topo = _topology(mesh)
    if len(v):
        out.append(_fmt_rows(v, b"v "))
        # one outward vertex normal per vertex, same index as its vertex (viewers shade smoothly)
        out.append(_fmt_rows(_vertex_normals(v, mesh.faces, topo), b"vn "))
    out.append(topo.obj_faces(mesh))
    return b"".join(out)


# --- '%.9g' of float32 values, vectorised (the OBJ writer's vertex and normal blocks) -------------
# For 1e-4 <= |x| < 1e8 '%.9g' is fixed notation: the 9 significant digits d = round(|x| * 10^(8-E)),
# E = floor(log10 |x|), with the decimal point after digit E (or "0." and -E-1 zeros before them when
# E < 0), trailing zeros and a bare point dropped. |x| * 10^(8-E) is computed in float64 (10^k is exact
# there, the product is off by <= half an ulp, < 6e-8 at 1e9); where that could move the rounding (the
# fraction within 1e-6 of one half) or the value is outside the range (zero, tiny, huge, subnormal,
# inf, nan), Python's '%.9g' formats it, so every byte is CPython's correctly rounded '%.9g'.
_FMT: Optional[Dict[str, np.ndarray]] = None  # the formatter's tables, built at its first use (not at import)
_W = 24  # bytes per number: sign, "0." and 3 zeros (E < 0), 9 digits each followed by a possible point


def _fmt_tables() -> Dict[str, np.ndarray]:
    global _FMT
    if _FMT is not None:
        return _FMT
    t = {"exp_e0": np.floor((np.arange(256) - 127) * np.log10(2.0)).astype(np.int64),  # floor(log10 2^(e-127)) (+-1)
         "pow10": 10.0 ** np.arange(-60, 61),  # 10.0**k at [k + 60] (exact for k >= 0)
         "lut3": np.frombuffer(b"".join(b"%03d\0" % i for i in range(1000)), np.uint32),
         "sig3": np.array([len(("%03d" % i).rstrip("0")) for i in range(1000)], np.int8)}  # up to the last non-zero
    # per column of the 24 bytes, the condition that keeps it (the last: the separator), as a threshold
    col_z = np.full(_W, 99); col_z[1:3] = -1; col_z[3:6] = np.arange(3)  # "0." and zero j: kept if < -E-1
    col_d = np.full(_W, 99); col_d[6:24:2] = np.arange(9)  # digit i: kept if i < max(L, E+1)
    col_p = np.full(_W, -100); col_p[7:23:2] = np.arange(8)  # point after digit i: kept if i == E < L-1
    fixed = np.zeros(_W, np.uint8); fixed[1:6] = np.frombuffer(b"0.000", np.uint8); fixed[7:23:2] = ord(".")
    # [code, 24] bool, code = ((E + 4) * 10 + L) * 2 + negative, L significant digits
    E, L, neg = (g.reshape(-1, 1) for g in np.meshgrid(np.arange(-4, 9), np.arange(10), np.arange(2), indexing="ij"))
    keep = (col_z < -1 - E) | (col_d < np.maximum(L, E + 1)) | (col_p == np.where(E < L - 1, E, -1))
    keep[:, 0] = neg[:, 0] == 1
    keep[:, _W - 1] = True
    t.update(fixed=fixed, keep=keep, keep_len=keep.sum(axis=1))
    _FMT = t  # one assignment: a racing thread builds its own equal copy
    return t


_FMT_CHUNK = 1 << 15  # rows per pass: bounds the working arrays (~100 bytes a row) for big meshes


def _fmt_rows(a: np.ndarray, prefix: bytes) -> bytes:
    """b''.join(prefix + b' '.join(b'%.9g' % c for c in row) + b'\\n' for row in a), a float32 [n, k]."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    if len(a) <= _FMT_CHUNK:
        return _fmt_chunk(a, prefix)
    return b"".join(_fmt_chunk(a[i:i + _FMT_CHUNK], prefix) for i in range(0, len(a), _FMT_CHUNK))


def _fmt_chunk(a: np.ndarray, prefix: bytes) -> bytes:
    t = _fmt_tables()
    rows, k = a.shape
    x = a.reshape(-1)
    u = x.view(np.uint32)
    with np.errstate(invalid="ignore"):
        ax = np.abs(x).astype(np.float64)
    E = t["exp_e0"][(u >> 23) & 0xFF]
    E += ax >= t["pow10"][E + 61]  # 10^(E0+1) <= |x|: one more (the table's floor is off by at most one)
    Ec = np.clip(E, -4, 8)
    y = ax * t["pow10"][68 - Ec]  # 10^(8-E)
    d = np.rint(y)
    with np.errstate(invalid="ignore"):
        ok = (E == Ec) & (ax >= 1e-4) & (d < 1e9) & (d >= 1e8) & (np.abs(y - np.floor(y) - 0.5) > 1e-6)
    di = np.where(ok, d, 1e8).astype(np.uint32)
    c0, c12 = np.divmod(di, 1000000)
    c1, c2 = np.divmod(c12, 1000)
    sig = np.where(c2 != 0, 6 + t["sig3"][c2], np.where(c1 != 0, 3 + t["sig3"][c1], t["sig3"][c0]))  # L: significant digits
    code = ((Ec + 4) * 10 + sig) * 2 + (u >> 31)
    g = np.empty((rows, len(prefix) + k * _W), np.uint8)
    g[:, :len(prefix)] = np.frombuffer(prefix, np.uint8)
    f = g[:, len(prefix):].reshape(rows, k, _W)  # a view: one row's k numbers
    f[:] = t["fixed"]
    f[:, :, 0] = ord("-")
    for j, c in enumerate((c0, c1, c2)):
        f[:, :, 6 + 6 * j:12 + 6 * j:2] = t["lut3"][c].view(np.uint8).reshape(rows, k, 4)[:, :, :3]
    sep = f[:, :, _W - 1]
    sep[:] = ord(" ")
    sep[:, -1] = ord("\n")
    keep = np.empty(g.shape, bool)
    keep[:, :len(prefix)] = True
    keep[:, len(prefix):].reshape(rows, k, _W)[:] = t["keep"].take(code.reshape(rows, k), axis=0)
    bad = ~ok.reshape(rows, k).all(axis=1)
    bad_rows = np.flatnonzero(bad)
    if len(bad_rows) == 0:
        return g.reshape(-1).take(np.flatnonzero(keep)).tobytes()
    keep[bad_rows] = False
    ends = np.cumsum((len(prefix) + t["keep_len"][code].reshape(rows, k).sum(axis=1)) * ~bad)
    body = g.reshape(-1).take(np.flatnonzero(keep)).tobytes()
    line = prefix + b" ".join([b"%.9g"] * k) + b"\n"
    out, pos = [], 0
    for r in bad_rows.tolist():
        e = int(ends[r])
        out.append(body[pos:e])
        out.append(line % tuple(a[r].tolist()))
        pos = e
    out.append(body[pos:])
    return b"".join(out)


class _Topology:
    """What the writers derive from the faces and part labels alone -- the bundle's for every predicted
    skull -- computed once per topology: the OBJ face block (20 ms of the 13k-vertex skull's OBJ), the
    GLB's per-part vertex sets and re-indexed triangles (np.unique: 2 ms), the normals' corner indices."""

    def __init__(self, mesh: Mesh):
        self.groups = _groups(mesh)
        fi = mesh.faces.astype(np.int64)
        self.faces64 = fi
        # corner-major vertex indices (corner 0 of every face, then 1, then 2): vertex_normals' order
        self.corners = np.ascontiguousarray(fi.T).ravel()
        self._obj: Optional[bytes] = None
        self._glb: Optional[list] = None
        self._glb_layout: Dict[bool, Optional[tuple]] = {}
        self._ply: Optional[bytes] = None
        # what _topology compares a mesh with (copies: the caller's arrays may change; faces64 is one)
        self.parts = None if mesh.parts is None else mesh.parts.copy()
        self.part_names = mesh.part_names
        self.n_vertices = len(mesh.vertices)

    def matches(self, mesh: Mesh) -> bool:
        """mesh has this topology's faces, part labels and vertex count (0.03 ms; hashing them was 0.8 ms)."""
        return (len(mesh.vertices) == self.n_vertices and mesh.part_names == self.part_names
                and mesh.faces.shape == self.faces64.shape and (mesh.parts is None) == (self.parts is None)
                and np.array_equal(mesh.faces, self.faces64)
                and (mesh.parts is None or np.array_equal(mesh.parts, self.parts)))

    def obj_faces(self, mesh: Mesh) -> bytes:
        if self._obj is None:
            f1 = self.faces64 + 1
            blocks = []
            for name, sel in self.groups:
                blocks.append(f"o {name}\n")
                if len(sel):
                    blocks.append(("f %d//%d %d//%d %d//%d\n" * len(sel)) % tuple(np.repeat(f1[sel], 2, axis=1).ravel().tolist()))
            self._obj = "".join(blocks).encode("ascii")
        return self._obj

    def glb_layout(self, mesh: Mesh) -> Optional[tuple]:
        """to_glb's cached parts (per mesh.sd_mm or not): its JSON text split where the parts' min and
        max go, the vertices of all parts in order (intp), where each part starts, and per part (start,
        count, index bytes); None where to_glb writes the reference (a part without triangles, or a
        part name holding the marker)."""
        key = mesh.sd_mm is not None
        if key not in self._glb_layout:
            groups, lay = self.glb_groups(mesh), None
            counts = [len(used) for _, used, _ in groups]
            if groups and min(counts) > 0:
                data = _glb_reference(mesh, _vertex_normals(mesh.vertices, mesh.faces, self), self,
                                      minmax=lambda pos: ("@M@", "@M@"))
                n_js = struct.unpack_from("<I", data, 12)[0]
                pieces = data[20:20 + n_js].decode("utf-8").rstrip(" ").split('"@M@"')  # the JSON ends with '}'
                starts = np.cumsum([0] + counts[:-1])
                if len(pieces) == 2 * len(groups) + 1:
                    lay = (pieces, np.concatenate([used for _, used, _ in groups]).astype(np.intp), starts,
                           [(int(a), c, idx) for a, c, (_, _, idx) in zip(starts, counts, groups)])
            self._glb_layout[key] = lay
        return self._glb_layout[key]

    def ply_faces(self, mesh: Mesh) -> bytes:
        """The PLY face block (a count byte 3 and three little-endian uint32 per triangle)."""
        if self._ply is None:
            f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<u4", (3,))])
            f["n"] = 3
            f["i"] = mesh.faces
            self._ply = f.tobytes()
        return self._ply

    def glb_groups(self, mesh: Mesh) -> list:
        """(name, vertices used, their triangles re-indexed as little-endian uint32 bytes) per part."""
        if self._glb is None:
            out = []
            for name, sel in self.groups:
                faces = mesh.faces[sel]
                used = np.unique(faces)
                remap = np.full(len(mesh.vertices), 0, np.uint32)
                remap[used] = np.arange(len(used), dtype=np.uint32)
                out.append((name, used, np.ascontiguousarray(remap[faces].reshape(-1), dtype="<u4").tobytes()))
            self._glb = out
        return self._glb


_TOPOLOGIES: List[_Topology] = []  # a few at most (default and mobile bundle, split parts, tests)


def _topology(mesh: Mesh) -> _Topology:
    for topo in _TOPOLOGIES:
        if topo.matches(mesh):
            return topo
    topo = _Topology(mesh)
    if len(_TOPOLOGIES) >= 8:
        _TOPOLOGIES.clear()
    _TOPOLOGIES.append(topo)
    return topo


def to_ply(mesh: Mesh) -> bytes:
    has_parts = mesh.parts is not None
    head = ["ply", "format binary_little_endian 1.0", "comment cranio skull mesh, millimetres, head frame"]
    if has_parts:
        head.append("comment part labels: " + " ".join(f"{i}={n}" for i, n in enumerate(mesh.part_names)))
    head += [f"element vertex {len(mesh.vertices)}", "property float x", "property float y", "property float z",
             "property float nx", "property float ny", "property float nz"]
    if has_parts:
        head.append("property uchar part")
    has_sd = mesh.sd_mm is not None
    if has_sd:  # per-vertex SD of the prediction, mm per axis (docs/result_schema.md)
        head.append("property float sd_mm")
    head += [f"element face {len(mesh.faces)}", "property list uchar uint vertex_indices", "end_header"]
    # the packed records x y z nx ny nz [part] [sd_mm] as byte columns (a structured array's 8 field
    # copies: 0.48 ms, these 4: 0.33)
    topo = _topology(mesh)
    nv = len(mesh.vertices)
    v = np.empty((nv, 24 + has_parts + 4 * has_sd), np.uint8)
    v[:, 0:12] = mesh.vertices.astype("<f4", copy=False).view(np.uint8).reshape(nv, 12)
    v[:, 12:24] = _vertex_normals(mesh.vertices, mesh.faces, topo).astype("<f4", copy=False).view(np.uint8).reshape(nv, 12)
    if has_parts:
        v[:, 24] = mesh.parts
    if has_sd:
        v[:, 24 + has_parts:] = mesh.sd_mm.astype("<f4", copy=False).view(np.uint8).reshape(nv, 4)
    return b"".join([("\n".join(head) + "\n").encode("ascii"), v, topo.ply_faces(mesh)])  # one copy


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Unit face normals (float32 arithmetic: np.cross's products and differences, per coordinate)."""
    fi = f.astype(np.int64)
    x, y, z = (np.ascontiguousarray(v[:, j]) for j in range(3))
    i0, i1, i2 = fi[:, 0], fi[:, 1], fi[:, 2]
    ax, ay, az = x[i0], y[i0], z[i0]
    e1x, e1y, e1z = x[i1] - ax, y[i1] - ay, z[i1] - az
    e2x, e2y, e2z = x[i2] - ax, y[i2] - ay, z[i2] - az
    n = np.empty((len(fi), 3), v.dtype)
    n[:, 0] = e1y * e2z - e1z * e2y
    n[:, 1] = e1z * e2x - e1x * e2z
    n[:, 2] = e1x * e2y - e1y * e2x
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 0, n / np.where(ln > 0, ln, 1), 0).astype(np.float32)


def to_stl(mesh: Mesh) -> bytes:
    header = b"cranio skull mesh, millimetres, head frame".ljust(80, b" ")
    rec = np.zeros(len(mesh.faces), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = _normals(mesh.vertices, mesh.faces)
    rec["v"] = mesh.vertices[mesh.faces.astype(np.int64)]
    return header + struct.pack("<I", len(mesh.faces)) + rec.tobytes()


def _pad4(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * (-len(b) % 4)


def to_glb(mesh: Mesh) -> bytes:
    """glTF 2.0 binary: one mesh/node per part, uint32 indices, float32 positions (mm) and normals.
    The bytes of _glb_reference: its JSON and index buffers are the topology's (cached) but for the
    parts' min/max, the vertex data is two gathers (the reference: 1.6 ms of fancy indexing, copies)."""
    topo = _topology(mesh)
    vnorm = _vertex_normals(mesh.vertices, mesh.faces, topo)
    lay = topo.glb_layout(mesh)
    if lay is None:
        return _glb_reference(mesh, vnorm, topo)
    pieces, used, starts, groups = lay
    pos = mesh.vertices.take(used, axis=0).astype("<f4", copy=False)
    nrm = vnorm.take(used, axis=0).astype("<f4", copy=False)
    lo, hi = np.minimum.reduceat(pos, starts, axis=0), np.maximum.reduceat(pos, starts, axis=0)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):  # json.dumps writes NaN / Infinity
        return _glb_reference(mesh, vnorm, topo)
    text = [pieces[0]]
    for a, b, after_min, after_max in zip(lo.tolist(), hi.tolist(), pieces[1::2], pieces[2::2]):
        text += ["[%s]" % ",".join(map(float.__repr__, a)), after_min, "[%s]" % ",".join(map(float.__repr__, b)), after_max]
    js = _pad4("".join(text).encode("utf-8"), b" ")
    sd = None if mesh.sd_mm is None else mesh.sd_mm.take(used).astype("<f4", copy=False)
    binary: List[Any] = []
    for (start, count, idx_bytes) in groups:  # the reference's buffer views, all multiples of 4 bytes
        binary += [pos[start:start + count], nrm[start:start + count], idx_bytes]
        if sd is not None:
            binary.append(sd[start:start + count])
    n_bin = sum(x.nbytes if isinstance(x, np.ndarray) else len(x) for x in binary)
    return b"".join([struct.pack("<IIIII", 0x46546C67, 2, 12 + 8 + len(js) + 8 + n_bin, len(js), 0x4E4F534A), js,
                     struct.pack("<II", n_bin, 0x004E4942), *binary])


def _glb_reference(mesh: Mesh, vnorm: Optional[np.ndarray] = None, topo: Optional[_Topology] = None,
                   minmax=None) -> bytes:
    """to_glb's bytes, built the plain way. ``minmax(pos)``: the accessors' (min, max) values instead of
    pos.min/max (the topology's JSON template puts markers there)."""
    bin_parts: List[bytes] = []
    offset = 0
    buffer_views, accessors, meshes, nodes, materials = [], [], [], [], []

    def add_view(data: bytes, target: int) -> int:
        nonlocal offset
        buffer_views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": target})
        padded = _pad4(data)
        bin_parts.append(padded)
        offset += len(padded)
        return len(buffer_views) - 1

    topo = topo or _topology(mesh)
    vnorm = _vertex_normals(mesh.vertices, mesh.faces, topo) if vnorm is None else vnorm
    for name, used, idx_bytes in topo.glb_groups(mesh):
        pos = np.ascontiguousarray(mesh.vertices[used], dtype="<f4")
        nrm = np.ascontiguousarray(vnorm[used], dtype="<f4")
        pv = add_view(pos.tobytes(), 34962)
        nv = add_view(nrm.tobytes(), 34962)
        iv = add_view(idx_bytes, 34963)
        first = len(accessors)
        lo, hi = minmax(pos) if minmax else (pos.min(axis=0).tolist(), pos.max(axis=0).tolist())
        accessors.append({"bufferView": pv, "componentType": 5126, "count": len(pos), "type": "VEC3",
                          "min": lo, "max": hi})
        accessors.append({"bufferView": nv, "componentType": 5126, "count": len(nrm), "type": "VEC3"})
        accessors.append({"bufferView": iv, "componentType": 5125, "count": len(idx_bytes) // 4, "type": "SCALAR"})
        attributes = {"POSITION": first, "NORMAL": first + 1}
        if mesh.sd_mm is not None:  # per-vertex SD (mm), a custom attribute (glTF: names start with "_")
            sv = add_view(np.ascontiguousarray(mesh.sd_mm[used], dtype="<f4").tobytes(), 34962)
            accessors.append({"bufferView": sv, "componentType": 5126, "count": len(pos), "type": "SCALAR"})
            attributes["_SD_MM"] = first + 3
        colour = PART_COLOURS.get(name, (0.9, 0.9, 0.9))
        materials.append({"name": name, "pbrMetallicRoughness": {"baseColorFactor": [*colour, 1.0],
                                                                 "metallicFactor": 0.0, "roughnessFactor": 0.8}})
        meshes.append({"name": name, "primitives": [{"attributes": attributes, "indices": first + 2, "mode": 4,
                                                     "material": len(materials) - 1}]})
        nodes.append({"name": name, "mesh": len(meshes) - 1})
    root = {"name": "skull (mm, head frame)", "scale": [0.001, 0.001, 0.001],
            "children": list(range(len(nodes)))}
    nodes.append(root)
    gltf = {"asset": {"version": "2.0", "generator": "cranio"}, "scene": 0,
            "scenes": [{"nodes": [len(nodes) - 1]}], "nodes": nodes, "meshes": meshes, "materials": materials,
            "accessors": accessors, "bufferViews": buffer_views, "buffers": [{"byteLength": offset}]}
    js = _pad4(json.dumps(gltf, separators=(",", ":")).encode("utf-8"), b" ")
    binary = b"".join(bin_parts)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(binary), 0x004E4942) + binary)


def vertex_normals(v: np.ndarray, f: np.ndarray, topo: Optional[_Topology] = None) -> np.ndarray:
    """Area-weighted unit vertex normals [V,3] float64 (float64 sums in face order); the skull's faces
    are wound outward, so these point out of the bone. A vertex in no triangle gets +z. ``topo``: f's
    cached topology (its index arrays), or None. The one copy: the export side (registration, anatomy,
    face-fit training) uses it too."""
    corners = topo.corners if topo is not None else np.ascontiguousarray(f.astype(np.int64).T).ravel()
    nf = len(corners) // 3
    i0, i1, i2 = corners[:nf], corners[nf:2 * nf], corners[2 * nf:]
    # per coordinate, contiguous: the face's corners a, b, c and e1 = b - a, e2 = c - a
    x, y, z = (np.ascontiguousarray(v[:, j], dtype=np.float64) for j in range(3))
    ax, ay, az = x.take(i0), y.take(i0), z.take(i0)
    e1x, e1y, e1z = x.take(i1) - ax, y.take(i1) - ay, z.take(i1) - az
    e2x, e2y, e2z = x.take(i2) - ax, y.take(i2) - ay, z.take(i2) - az
    # area-weighted face normals e1 x e2 (np.cross's arithmetic, without its overhead)
    fn = (e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x)
    # one bincount per component over the corners in corner-major order (corner 0 of every face, then
    # corner 1, then corner 2), adding in array order: the same float64 sums as the np.add.at per corner
    # (and the former single bincount over (vertex, component) bins) -- bitwise
    vn = np.empty((len(v), 3))
    for j in range(3):
        vn[:, j] = np.bincount(corners, weights=np.concatenate((fn[j], fn[j], fn[j])), minlength=len(v))
    ln = np.sqrt((vn[:, 0] * vn[:, 0] + vn[:, 1] * vn[:, 1]) + vn[:, 2] * vn[:, 2])  # np.linalg.norm's order
    zero = ~(ln > 0)  # no area (or NaN): +z
    ln[zero] = 1
    vn /= ln[:, None]
    vn[zero] = (0.0, 0.0, 1.0)
    return vn


def _vertex_normals(v: np.ndarray, f: np.ndarray, topo: Optional[_Topology] = None) -> np.ndarray:
    """vertex_normals as the mesh writers store them (float32)."""
    return vertex_normals(v, f, topo).astype(np.float32)


# -- readers (scan input) ------------------------------------------------------------------------

def read_mesh(path: Union[str, os.PathLike]) -> Mesh:
    """Read a triangle mesh (or a point cloud: no faces) from .obj / .ply / .stl; polygons are fan-triangulated."""
    from .fsio import MAX_INPUT_BYTES, display, read_regular_file
    p = Path(display(path))
    # regular files only, bounded (a FIFO or /dev/zero is refused before any read)
    data = read_regular_file(path, MAX_INPUT_BYTES, ScanError)
    if not data:
        raise ScanError(f"{p}: file is empty (0 bytes)")
    ext = p.suffix.lower().lstrip(".")
    try:
        if ext == "obj":
            v, f = _read_obj(data)
        elif ext == "ply":
            v, f = _read_ply(data)
        elif ext == "stl":
            v, f = _read_stl(data)
        else:
            raise ScanError(f"{p}: unsupported mesh format {ext!r} (use .obj, .ply or .stl)")
    except ScanError as e:
        raise ScanError(f"{p}: {e}") from None
    except (ValueError, IndexError, OverflowError, struct.error, UnicodeDecodeError) as e:  # OverflowError: fuzzing
        raise ScanError(f"{p}: malformed {ext.upper()} file ({e})") from None
    if len(v) < 3:
        raise ScanError(f"{p}: mesh has only {len(v)} vertices")
    if not np.isfinite(v).all():
        raise ScanError(f"{p}: vertex coordinates contain NaN or inf")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ScanError(f"{p}: face index out of range for {len(v)} vertices")
    return Mesh(v, f)


def _strict(conv):
    """float / int without the underscores Python allows ("1_0" is 10): the C++ reader (std::from_chars)
    refuses them, so both readers share one number rule. Used only when the file has an underscore at all."""
    def parse(x):
        if ("_" if isinstance(x, str) else b"_") in x:
            kind = "float" if conv is float else "int() with base 10"
            raise ValueError(f"could not convert string to float: {x!r}" if conv is float
                             else f"invalid literal for {kind}: {x!r}")
        return conv(x)
    return parse


def _list_length(n: int, element: str, available: int) -> int:
    """A PLY list length, bounded: never negative, never past the data, and a face needs 3 indices."""
    if n < 0:
        raise ScanError(f"PLY {element} list has a negative length ({n})")
    if n > available:
        raise ScanError(f"PLY {element} list of {n} entries runs past the end of the data")
    if element == "face" and n < 3:
        raise ScanError(f"PLY face with {n} vertex indices (a face needs at least 3)")
    return n


def _fan_uniform(idx: np.ndarray) -> np.ndarray:
    """Fan-triangulate [F, n] polygons (n >= 3) in one step, in the order _fan gives."""
    n = idx.shape[1]
    tris = np.stack([np.repeat(idx[:, :1], n - 2, axis=1), idx[:, 1:-1], idx[:, 2:]], axis=2)
    return tris.reshape(-1, 3)


def _fan(polys: List[List[int]]) -> np.ndarray:
    tris = [(poly[0], poly[i], poly[i + 1]) for poly in polys for i in range(1, len(poly) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _read_obj(data: bytes):
    verts, polys = [], []
    num, whole = (float, int) if b"_" not in data else (_strict(float), _strict(int))
    for line in data.decode("utf-8", errors="replace").splitlines():
        t = line.split()
        if not t:
            continue
        if t[0] == "v":
            verts.append([num(x) for x in t[1:4]])
        elif t[0] == "f":
            idx = [whole(x.split("/")[0]) for x in t[1:]]
            n = len(verts)
            polys.append([i - 1 if i > 0 else n + i for i in idx])
    return np.asarray(verts, np.float64).reshape(-1, 3), _fan(polys)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(data: bytes):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanError("not a PLY file (no 'ply' magic or 'end_header')")
    nl = data.find(b"\n", end)
    header = data[:end].decode("ascii", errors="replace").splitlines()
    body = data[nl + 1:]
    fmt, elements = None, []
    for line in header:
        t = line.split()
        if not t:
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "element":
            elements.append([t[1], _strict(int)(t[2]), []])
        elif t[0] == "property" and elements:
            pr = t[1:]
            types = pr[1:3] if pr[:1] == ["list"] else pr[:1]
            if len(pr) < (4 if pr[:1] == ["list"] else 2) or any(x not in _PLY_TYPES for x in types):
                raise ScanError(f"unsupported PLY property {' '.join(pr)!r} of element {elements[-1][0]!r}")
            elements[-1][2].append(pr)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ScanError(f"unsupported PLY format {fmt!r}")
    for name, count, props in elements:
        if count < 0:
            raise ScanError(f"PLY element {name!r} has a negative count")
        if name == "vertex" and not all(c in [pr[-1] for pr in props] for c in "xyz"):
            raise ScanError("PLY vertex element lacks an x, y or z property")
        if name == "face" and not any(pr[0] == "list" for pr in props):
            raise ScanError("PLY face element has no list property (vertex indices)")
    # an element without properties occupies no bytes: skip it (a huge count must not spin)
    elements = [e for e in elements if e[2]]
    verts, polys = None, []
    if fmt == "ascii":
        tokens = body.split()
        num, whole = (float, int) if b"_" not in body else (_strict(float), _strict(int))
        pos = 0
        for name, count, props in elements:
            for _ in range(count):
                row = []
                for pr in props:
                    if pr[0] == "list":
                        n = _list_length(whole(tokens[pos]), name, len(tokens) - pos - 1); pos += 1
                        row.append([whole(x) for x in tokens[pos:pos + n]]); pos += n
                    else:
                        row.append(num(tokens[pos])); pos += 1
                if name == "vertex":
                    verts = verts if verts is not None else []
                    names = [pr[-1] for pr in props]
                    verts.append([row[names.index(c)] for c in "xyz"])
                elif name == "face":
                    polys.append(next(x for x in row if isinstance(x, list)))
        return np.asarray(verts or [], np.float64).reshape(-1, 3), _fan(polys)
    end_c = "<" if fmt == "binary_little_endian" else ">"
    pos = 0
    for name, count, props in elements:
        if all(pr[0] != "list" for pr in props):
            dt = np.dtype([(pr[1], end_c + _PLY_TYPES[pr[0]]) for pr in props])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=pos)
            pos += dt.itemsize * count
            if name == "vertex":
                verts = np.stack([arr[c].astype(np.float64) for c in "xyz"], axis=1)
            continue
        # list properties (faces): fast path for all-triangle meshes, general loop otherwise
        if name == "face" and len(props) == 1 and count:
            # fast path: every face has as many indices as the first (triangles, quads, or a hostile
            # 20 M empty faces), checked in one vectorised pass instead of a Python loop per face
            ct, it = np.dtype(end_c + _PLY_TYPES[props[0][1]]), np.dtype(end_c + _PLY_TYPES[props[0][2]])
            if pos + ct.itemsize > len(body):
                raise ScanError("PLY face data is truncated")
            n0 = _list_length(int(np.frombuffer(body, ct, 1, pos)[0]), name, (len(body) - pos) // it.itemsize)
            rec = np.dtype([("n", ct), ("i", it, (n0,))])
            if pos + rec.itemsize * count <= len(body):
                arr = np.frombuffer(body, dtype=rec, count=count, offset=pos)
                if np.all(arr["n"] == n0):
                    pos += rec.itemsize * count
                    if verts is None:  # found by fuzzing: faces before (or without) the vertex element
                        raise ScanError("PLY has no vertex element before its faces")
                    idx = arr["i"].astype(np.int64).reshape(count, n0)
                    if n0 == 3:
                        return verts, idx
                    return verts, _fan_uniform(idx)
        for _ in range(count):
            row = []
            for pr in props:
                if pr[0] == "list":
                    ct, it = np.dtype(end_c + _PLY_TYPES[pr[1]]), np.dtype(end_c + _PLY_TYPES[pr[2]])
                    n = int(np.frombuffer(body, ct, 1, pos)[0]); pos += ct.itemsize
                    n = _list_length(n, name, (len(body) - pos) // it.itemsize)
                    row.append(np.frombuffer(body, it, n, pos).astype(np.int64).tolist()); pos += it.itemsize * n
                else:
                    pos += np.dtype(_PLY_TYPES[pr[0]]).itemsize
            if name == "face":
                polys.append(row[0])      # row holds only the list properties here
    if verts is None:
        raise ScanError("PLY has no vertex element")
    return verts, _fan(polys)


def _read_stl(data: bytes):
    if len(data) >= 84:
        n = struct.unpack_from("<I", data, 80)[0]
        if 84 + 50 * n == len(data):
            rec = np.frombuffer(data, dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")],
                                count=n, offset=84)
            return _weld(rec["v"].reshape(-1, 3).astype(np.float64))
    text = data.decode("ascii", errors="replace")
    if not text.lstrip().startswith("solid"):
        raise ScanError("not an STL file (binary size mismatch and no 'solid' header)")
    num = float if "_" not in text else _strict(float)
    pts = [[num(x) for x in line.split()[1:4]] for line in text.splitlines() if line.strip().startswith("vertex")]
    if len(pts) % 3:
        raise ScanError("ASCII STL vertex count is not a multiple of 3")
    return _weld(np.asarray(pts, np.float64).reshape(-1, 3))


def _weld(corners: np.ndarray):
    """STL stores triangle soup; merge identical corners so the scan fit sees a connected surface.

    Vertices come out sorted lexicographically (NaN last, -0.0 == 0.0, the first corner of a run kept),
    the rule tools/mesh_read.cc follows: numpy.unique(axis=0)'s result, by a stable lexsort of the three
    float columns instead of numpy.unique's sort of the rows as structured (void) records."""
    corners = np.asarray(corners, np.float64)
    order = np.lexsort((corners[:, 2], corners[:, 1], corners[:, 0]))
    s = corners[order]
    first = np.ones(len(s), bool)
    first[1:] = (s[1:] != s[:-1]).any(axis=1)  # NaN != NaN: NaN corners are never merged, as in numpy.unique
    inv = np.empty(len(s), np.int64)
    inv[order] = np.cumsum(first) - 1
    return s[first], inv.reshape(-1, 3)
