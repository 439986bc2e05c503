"""Registration of arbitrary meshes to the template topologies: rigid ICP, then optimal-step NICP."""
from .icp import RigidResult, rigid_icp
from .nicp import NICPResult, nicp, vertex_normals

__all__ = ["RigidResult", "rigid_icp", "NICPResult", "nicp", "vertex_normals", "register"]


def register(template_vertices, template_faces, target_vertices, target_faces=None, *,
             with_scale: bool = False, rigid_init=None, **nicp_kwargs):
    """Template -> target: rigid (or similarity) ICP, then NICP. Returns (RigidResult, NICPResult);
    NICPResult.vertices are in the target's frame, rigid.inverse_apply brings them to the template's."""
    from cranio.scan_fit import ScanSurface

    surf = ScanSurface(target_vertices, target_faces)
    rig = rigid_icp(template_vertices, target_vertices, target_faces, source_faces=template_faces,
                    with_scale=with_scale, init=rigid_init, target_surface=surf)
    res = nicp(rig.apply(template_vertices), template_faces, target_vertices, target_faces,
               target_surface=surf, **nicp_kwargs)
    return rig, res
