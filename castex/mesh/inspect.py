"""``castex inspect``: a truthful report of what a mesh file holds (counts, bounds, UVs,
materials, textures, topology, warnings), from a mesh loaded by :mod:`castex.mesh.load`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .data import MeshData
from .load import load_mesh
from .process import topology_stats
from .unwrap import uv_stats


# --------------------------------------------------------------------------- inspect
def inspect_mesh(path: str | Path) -> dict[str, Any]:
    """A truthful, JSON-able report of what a mesh file holds.

    Keys: file, format, file_counts, vertices, faces, bbox_min/max/extent, uv
    (present, faces_with_uv, coverage [fraction of the unit square covered],
    overlap, out_of_unit_square), materials, textures, normals, watertight,
    components, boundary_edges, non_manifold_edges, euler_characteristic, genus
    (only for a closed, manifold, single-component mesh), degenerate_faces,
    duplicate_faces, warnings.
    """
    return mesh_report(load_mesh(path))


def mesh_report(mesh: MeshData) -> dict[str, Any]:
    """:func:`inspect_mesh`'s report for a mesh already loaded by :func:`load_mesh`."""
    m = mesh.meta
    pos = mesh.positions
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    report: dict[str, Any] = {
        "file": m["source"],
        "format": m["format"],
        "file_counts": m["file_counts"],
        "vertices": mesh.num_vertices,
        "faces": mesh.num_faces,
        "bbox_min": lo.tolist(),
        "bbox_max": hi.tolist(),
        "bbox_extent": (hi - lo).tolist(),
        "normals": mesh.normals is not None,
    }
    uv: dict[str, Any] = {"present": mesh.uvs is not None, "faces_with_uv": m["uv_faces"]}
    if mesh.uvs is not None:
        uv.update(uv_stats(mesh.uvs, mesh.faces, size=512))
    report["uv"] = uv
    report["materials"] = m["materials"]
    report["textures"] = {slot: {"file": m["texture_files"].get(slot), "size": m["texture_sizes"][slot]}
                          for slot in mesh.textures}
    report["material_names"] = list(m.get("material_names") or [])
    if mesh.material_textures:  # several materials: the images of each
        report["material_textures"] = {
            name: {slot: {"file": files.get(slot), "size": sizes[slot]} for slot in sizes}
            for name, files, sizes in zip(report["material_names"], m["material_texture_files"],
                                          m["material_texture_sizes"])}
    report["nodes"] = list(m.get("nodes") or [])
    report.update(topology_stats(mesh.positions, mesh.faces))
    report["warnings"] = list(m["warnings"])
    return report


def format_report(report: dict[str, Any]) -> str:
    """Human-readable form of :func:`inspect_mesh`'s report."""
    def vec(v):
        return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"

    lines = [f"{report['file']}  [{report['format']}]"]
    fc = report.get("file_counts") or {}
    counts = f"  vertices {report['vertices']}, triangles {report['faces']}"
    if fc:
        counts += f"   (file: {fc['v']} v, {fc['vt']} vt, {fc['vn']} vn, {fc['f']} f"
        counts += f", {fc['f_non_triangle']} non-triangle faces triangulated)" if fc.get("f_non_triangle") else ")"
    lines.append(counts)
    lines.append(f"  bbox {vec(report['bbox_min'])} .. {vec(report['bbox_max'])}  extent {vec(report['bbox_extent'])}")
    uv = report["uv"]
    if uv["present"]:
        lines.append(
            f"  UVs on {uv['faces_with_uv']}/{report['faces']} faces; coverage {uv['coverage']:.1%} of the unit square, "
            f"overlap {uv['overlap']:.2%}, {uv['out_of_unit_square']:.1%} of UV area outside [0,1]²"
        )
    else:
        lines.append(f"  UVs: none ({uv['faces_with_uv']} faces with UVs) — the unwrap stage will run xatlas")
    lines.append(f"  normals in file: {'yes' if report['normals'] else 'no'}")
    if report["materials"]:
        for mat in report["materials"]:
            extra = ", ".join(f"{k[:-5]}={v}" for k, v in mat.items() if k.endswith("_file"))
            lines.append(f"  material {mat['name']!r}: {mat['faces']} faces" + (f"; {extra}" if extra else ""))
    if report["textures"]:
        for slot, t in report["textures"].items():
            lines.append(f"  texture {slot}: {t['size'][1]}x{t['size'][0]} ({t['file']})")
    elif report.get("material_textures"):
        for name, slots in report["material_textures"].items():
            for slot, t in slots.items():
                lines.append(f"  material {name!r} texture {slot}: {t['size'][1]}x{t['size'][0]} ({t['file']})")
    else:
        lines.append("  textures: none")
    if len(report.get("material_names") or []) > 1:
        lines.append(f"  {len(report['material_names'])} materials: one texture set each "
                     "(--merge-materials: one atlas for all)")
    g = report["genus"]
    lines.append(
        f"  watertight: {'yes' if report['watertight'] else 'no'}; components {report['components']}; "
        f"boundary edges {report['boundary_edges']}; non-manifold edges {report['non_manifold_edges']}; "
        f"Euler characteristic {report['euler_characteristic']}; genus {g if g is not None else 'n/a (not a closed manifold surface)'}"
    )
    lines.append(f"  degenerate triangles {report['degenerate_faces']}; duplicate triangles {report['duplicate_faces']}")
    for w in report["warnings"]:
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
