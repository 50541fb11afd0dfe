"""Short human summaries of run reports (the CLI prints these unless ``--json``)."""

from __future__ import annotations

from typing import Any


def _topology_line(t: dict[str, Any] | None) -> str:
    if t is None:
        return "topology: not checked"
    if t.get("watertight"):
        head = "watertight"
    else:
        bits = []
        if t.get("boundary_edges"):
            bits.append(f"{t['boundary_edges']} boundary edges in {t.get('boundary_loops')} loops")
        if t.get("nonmanifold_edges"):
            bits.append(f"{t['nonmanifold_edges']} non-manifold edges")
        if t.get("nonmanifold_vertices"):
            bits.append(f"{t['nonmanifold_vertices']} non-manifold vertices")
        if not t.get("oriented", True):
            bits.append("inconsistently oriented")
        head = "NOT watertight (" + (", ".join(bits) or "see report") + ")"
    genus = t.get("genus")
    return (
        f"topology: {head}; {t.get('components')} component(s), euler {t.get('euler')}"
        + (f", genus {genus}" if genus is not None else "")
    )


def format_reconstruct_summary(report: dict[str, Any]) -> str:
    inp, grid, mesh, timings = report["input"], report["grid"], report["mesh"], report["timings"]
    lines = [
        f"recon: {inp['path']}: {inp['points_read']:,} points read, {inp['dropped']:,} dropped"
        f" -> {mesh['faces']:,} faces, {mesh['vertices']:,} vertices in {timings['total']:.2f} s"
        f" (peak memory {report['peak_memory_mb']:.0f} MiB)",
        f"  normals: {report['normals'].get('source')}, oriented by {report['normals'].get('method')}"
        + (
            f" ({report['normals'].get('components')} component(s), {report['normals'].get('flips')} flips)"
            if report["normals"].get("components") is not None
            else ""
        ),
        f"  grid: {grid['kind']} {grid['resolution']} (shape {'x'.join(map(str, grid['shape']))},"
        f" voxel {grid['voxel_size']:.4g}), {grid['points_evaluated']:,} points evaluated",
        "  " + _topology_line(report.get("topology")),
    ]
    v = report.get("validation") or {}
    if v.get("skipped"):
        lines.append(f"  vs scikit-image: skipped ({v['skipped']})")
    elif v:
        rel = v.get("area_rel_diff")
        lines.append(
            f"  vs scikit-image: Hausdorff {v['hausdorff_voxels']:.3g} voxel, area difference "
            + (f"{100 * rel:.3g}%" if rel is not None else "n/a")
        )
    tl = report.get("tiled")
    if tl:
        lines.append(f"  tiles: {'x'.join(map(str, tl['tiles']))} on {tl['scheduler']} ({tl['workers']} worker(s)), "
                     f"peak memory per worker {tl.get('worker_peak_mb', 0):.0f} MiB"
                     + (" - unchanged, nothing to do" if tl.get("unchanged") else ""))
    a = mesh.get("attributes") or {}
    if a.get("computed"):
        line = f"  vertex attributes: {', '.join(a['computed'])}"
        d = a.get("sample_distance")
        if d and d.get("p95") is not None:
            line += f"; sample distance p50 {d['p50']:.3g}, p95 {d['p95']:.3g}, max {d['max']:.3g}"
        lines.append(line)
    for note in report.get("notes", []):
        lines.append(f"  note: {note}")
    if mesh.get("path"):
        lines.append(f"  mesh: {mesh['path']}" + (f"   report: {report['report_path']}" if report.get("report_path") else ""))
    return "\n".join(lines)
