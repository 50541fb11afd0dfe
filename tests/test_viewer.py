"""The self-contained interactive mesh page (recon.report.viewer)."""

import base64
import json
import re

import numpy as np

from recon import synthetic
from recon.mesh.mesh import Mesh
from recon.report.viewer import viewer_html, write_viewer_html


def _data(page: str) -> dict:
    return json.loads(re.search(r"const D = (\{.*?\});", page).group(1))


def _sphere_mesh():
    from recon.extract.marching_cubes import marching_cubes

    x = np.linspace(-1.3, 1.3, 40)
    g = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2) - 1.0
    return marching_cubes(g.astype(np.float32), 0.0, spacing=(x[1] - x[0],) * 3, origin=(x[0],) * 3)


def test_page_embeds_the_mesh_and_needs_no_network(tmp_path):
    mesh = _sphere_mesh()
    path = tmp_path / "s.view.html"
    write_viewer_html(mesh, path, title="sphere <1>")
    page = path.read_text()
    assert "<script src" not in page and "http" not in page.split("<script>")[1]  # nothing fetched
    assert "sphere &lt;1&gt;" in page  # the title is escaped
    d = _data(page)
    pos = np.frombuffer(base64.b64decode(d["positions"]), dtype="<f4").reshape(-1, 3)
    idx = np.frombuffer(base64.b64decode(d["indices"]), dtype="<u4").reshape(-1, 3)
    assert len(idx) == mesh.n_faces and np.array_equal(idx, mesh.faces)
    # positions centred and scaled into the unit cube, same shape
    v = mesh.vertices
    c = (v.min(axis=0) + v.max(axis=0)) / 2
    np.testing.assert_allclose(pos, (v - c) / np.abs(v - c).max(), atol=1e-6)


def test_large_meshes_are_clustered_under_the_limit():
    mesh = _sphere_mesh()
    page = viewer_html(mesh, max_faces=2000)
    idx = np.frombuffer(base64.b64decode(_data(page)["indices"]), dtype="<u4").reshape(-1, 3)
    assert 200 < len(idx) <= 2000
    assert "clustered" in page


def test_colours_follow_the_mesh_attributes():
    mesh = _sphere_mesh()
    n = mesh.n_vertices
    red = Mesh(mesh.vertices, mesh.faces, {"colors": np.tile([1.0, 0.0, 0.0], (n, 1))})
    c = np.frombuffer(base64.b64decode(_data(viewer_html(red))["colors"]), dtype=np.uint8).reshape(-1, 3)
    assert (c == [255, 0, 0]).all()
    obs = (mesh.vertices[:, 2] < 0.5).astype(np.uint8)
    lid = Mesh(mesh.vertices, mesh.faces, {"observed": obs})
    page = viewer_html(lid)
    c = np.frombuffer(base64.b64decode(_data(page)["colors"]), dtype=np.uint8).reshape(-1, 3)
    assert "lid" in page and (c[obs == 0, 2] > c[obs == 0, 0]).all()  # lids tinted blue
    assert (c[obs == 1] == c[obs == 1][0]).all()  # the data plain grey
