"""Thumbnail pictures of meshes, rendered offscreen (no display needed).

:func:`render_mesh_png` draws a mesh with PyVista/VTK offscreen (EGL or OSMesa
builds of VTK need no X server) and writes a PNG atomically.  Where VTK cannot
render at all (no EGL/OSMesa, a broken GL), it falls back to a matplotlib
``plot_trisurf`` picture with the same framing, and says which renderer it used.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from recon.io._atomic import atomic_write_bytes
from recon.mesh.mesh import Mesh

# A fixed camera and palette, so a mesh always gives the same picture.
_BACKGROUND = (1.0, 1.0, 1.0)
_SURFACE = (0.55, 0.68, 0.85)
_EDGES = (0.25, 0.3, 0.4)
_VIEW_DIRECTION = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)  # isometric, from +x +y +z
_MAX_EDGE_FACES = 5_000  # above this, drawn edges would paint the picture solid


def _as_size(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)):
        w = h = int(size)
    else:
        try:
            w, h = (int(s) for s in size)
        except (TypeError, ValueError):
            raise ValueError(f"size: expected an int or a (width, height) pair, got {size!r}") from None
    if w < 16 or h < 16:
        raise ValueError(f"size: expected at least 16x16 pixels, got {w}x{h}")
    return w, h


def _encode_png(rgb: np.ndarray) -> bytes:
    from matplotlib import image as mpl_image

    buf = io.BytesIO()
    mpl_image.imsave(buf, np.ascontiguousarray(rgb), format="png")
    return buf.getvalue()


def _render_vtk(mesh: Mesh, size: tuple[int, int]) -> np.ndarray:
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkLogger

    # VTK probes for an X server before it settles on EGL/OSMesa and logs a warning when there is none.
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    pv.OFF_SCREEN = True
    faces = np.asarray(mesh.faces, dtype=np.int64)
    cells = np.hstack([np.full((len(faces), 1), 3, dtype=np.int64), faces]).ravel()
    poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), cells)
    colours = _vertex_colours(mesh)
    paint = {"color": _SURFACE}
    if colours is not None:  # the scan's colours
        poly.point_data["RGB"] = colours
        paint = {"scalars": "RGB", "rgb": True}
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    try:
        plotter.set_background(_BACKGROUND)
        plotter.add_mesh(
            poly,
            **paint,
            show_edges=mesh.n_faces <= _MAX_EDGE_FACES,
            edge_color=_EDGES,
            line_width=0.5,
            smooth_shading=False,
        )
        center = np.asarray(poly.center)
        radius = max(float(np.linalg.norm(np.ptp(poly.points, axis=0))) / 2.0, 1e-12)
        plotter.camera_position = [
            tuple(center + 3.0 * radius * _VIEW_DIRECTION),
            tuple(center),
            (0.0, 0.0, 1.0),
        ]
        plotter.reset_camera()
        return np.asarray(plotter.screenshot(return_img=True))[..., :3]
    finally:
        plotter.close()


def _vertex_colours(mesh: Mesh) -> np.ndarray | None:
    """(V, 3) uint8 of the mesh's ``colors`` vertex attribute, or None."""
    c = mesh.vertex_attributes.get("colors")
    if c is None:
        return None
    return np.rint(np.clip(np.nan_to_num(np.asarray(c, dtype=np.float64)), 0.0, 1.0) * 255).astype(np.uint8)


def _render_matplotlib(mesh: Mesh, size: tuple[int, int]) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi, facecolor=_BACKGROUND)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1), projection="3d")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    surf = ax.plot_trisurf(v[:, 0], v[:, 1], np.asarray(mesh.faces), v[:, 2], color=_SURFACE, linewidth=0.1,
                           edgecolor=_EDGES if mesh.n_faces <= _MAX_EDGE_FACES else None, shade=True)
    colours = _vertex_colours(mesh)
    if colours is not None:  # each face the mean of its corners' colours
        surf.set_facecolor(colours[np.asarray(mesh.faces)].mean(axis=1) / 255.0)
    lo, hi = v.min(axis=0), v.max(axis=0)
    half = max(float(np.max(hi - lo)) / 2.0, 1e-12)
    mid = (lo + hi) / 2.0
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=35.264, azim=45.0)  # the isometric direction of the VTK view
    ax.set_axis_off()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def render_mesh_png(mesh: Mesh, path: str | Path, size: int | tuple[int, int] = (256, 256)) -> str:
    """Render ``mesh`` offscreen from a fixed isometric view and write it as a PNG, atomically.

    Parameters
    ----------
    mesh : Mesh
        ``vertices`` (V, 3) float, ``faces`` (F, 3) int; F must be at least 1.  Painted with its
        ``colors`` vertex attribute when it has one, else in a fixed blue-grey.
    path : str or Path
        The PNG to write (its folder is created).
    size : int or (int, int), default: (256, 256)
        Picture width and height in pixels (an int gives a square).

    Returns
    -------
    str
        The renderer used: ``"vtk"`` (PyVista offscreen) or ``"matplotlib"`` (the fallback when VTK
        cannot render here).

    Raises
    ------
    ValueError
        An empty mesh or a size under 16x16 pixels.
    """
    size = _as_size(size)
    if mesh.n_faces == 0 or mesh.n_vertices == 0:
        raise ValueError(f"render_mesh_png: the mesh is empty ({mesh.n_vertices} vertices, {mesh.n_faces} faces)")
    try:
        rgb, renderer = _render_vtk(mesh, size), "vtk"
    except Exception:  # no usable offscreen GL in this VTK build: draw it with matplotlib instead
        rgb, renderer = _render_matplotlib(mesh, size), "matplotlib"
    atomic_write_bytes(path, _encode_png(rgb))
    return renderer
