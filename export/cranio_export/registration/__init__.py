"""Registration of arbitrary meshes to the template topologies: rigid ICP, then optimal-step NICP."""
from .icp import RigidResult, rigid_icp
from .nicp import NICPResult, nicp, vertex_normals

__all__ = ["RigidResult", "rigid_icp", "NICPResult", "nicp", "vertex_normals", "register", "clean_target"]


def clean_target(vertices, faces=None, weld_mm: float = 1e-4):
    """Weld vertices closer than weld_mm (STL soups, CT marching-cubes seams), drop triangles with a
    repeated vertex and duplicate triangles, and unused vertices. Point clouds only lose duplicates."""
    import numpy as np

    v = np.asarray(vertices, np.float64)
    key = np.round(v / weld_mm).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    v = v[first]
    if faces is None:
        return v, None
    f = inv[np.asarray(faces, np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(keep)]
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def register(template_vertices, template_faces, target_vertices, target_faces=None, *,
             with_scale: bool = False, rigid_init=None, **nicp_kwargs):
    """Template -> target: rigid (or similarity) ICP, then NICP. Returns (RigidResult, NICPResult);
    NICPResult.vertices are in the target's frame, rigid.inverse_apply brings them to the template's.

    The target is cleaned first (:func:`clean_target`: duplicate vertices welded, degenerate and
    repeated triangles and unused vertices dropped), as CT-derived surfaces often need."""
    from cranio.scan_fit import ScanSurface

    target_vertices, target_faces = clean_target(target_vertices, target_faces)
    surf = ScanSurface(target_vertices, target_faces)
    rig = rigid_icp(template_vertices, target_vertices, target_faces, source_faces=template_faces,
                    with_scale=with_scale, init=None, target_surface=surf)
    if rigid_init is not None:
        # a given start can sit in a local minimum: keep it only if it ends better than the global search
        own = rigid_icp(template_vertices, target_vertices, target_faces, source_faces=template_faces,
                        with_scale=with_scale, init=rigid_init, target_surface=surf)
        if own.rms <= rig.rms:
            rig = own
    res = nicp(rig.apply(template_vertices), template_faces, target_vertices, target_faces,
               target_surface=surf, **nicp_kwargs)
    return rig, res
