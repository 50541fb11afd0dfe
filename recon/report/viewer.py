"""A mesh as one self-contained HTML page with an interactive 3D view (WebGL, offline).

:func:`viewer_html` embeds the mesh (vertex clustering keeps it under ``max_faces``), its per-vertex
colour (the scan's colours when the mesh carries them, else the lids of a closed reconstruction
tinted, else the distance to the nearest sample on a colour ramp) and a small viewer written here:
drag to turn, wheel to zoom, double-click to reset.  No network, no library: the page works from
the output folder as it is, in any browser with WebGL.
"""

from __future__ import annotations

import base64
import html
import json

import numpy as np

from recon.mesh.mesh import Mesh

MAX_FACES = 150_000
"""Faces a page carries at most (about 2.5 MB of base64); larger meshes are clustered down."""


def _cluster(v: np.ndarray, f: np.ndarray, colors: np.ndarray, max_faces: int):
    """Vertex clustering on a grid fine enough to keep about ``max_faces`` faces."""
    if len(f) <= max_faces:
        return v, f, colors
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = float((hi - lo).max()) or 1.0
    cells = max(8, int(np.sqrt(max_faces / 2.0) * 1.2))
    while True:
        q = np.floor((v - lo) / extent * cells).astype(np.int64)
        key = (q[:, 0] * (cells + 1) + q[:, 1]) * (cells + 1) + q[:, 2]
        uniq, inv = np.unique(key, return_inverse=True)
        nf = inv[f]
        keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
        if keep.sum() <= max_faces or cells <= 8:
            break
        cells = int(cells * 0.8)
    count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)[:, None]
    cv = np.zeros((len(uniq), 3))
    np.add.at(cv, inv, v)
    cc = np.zeros((len(uniq), 3))
    np.add.at(cc, inv, colors)
    return cv / count, nf[keep], cc / count


def vertex_colours(mesh: Mesh) -> tuple[np.ndarray, str]:
    """(V, 3) colours in 0..1 for the view, and what they show."""
    attrs = mesh.vertex_attributes
    n = mesh.n_vertices
    if "colors" in attrs:
        return np.clip(np.asarray(attrs["colors"], dtype=np.float64), 0, 1), "scan colour"
    if "observed" in attrs:
        obs = np.asarray(attrs["observed"]).astype(bool)
        c = np.where(obs[:, None], [0.85, 0.85, 0.85], [0.56, 0.72, 0.87])
        return c, "grey: seen by a scan, blue: lid over a hole"
    if "sample_distance" in attrs:
        d = np.asarray(attrs["sample_distance"], dtype=np.float64)
        top = float(np.percentile(d, 99)) or 1.0
        t = np.clip(d / top, 0, 1)[:, None]
        c = (1 - t) * np.array([0.17, 0.35, 0.75]) + t * np.array([0.98, 0.82, 0.15])
        return c, "distance to the nearest sample (blue near, yellow far)"
    return np.full((n, 3), 0.8), "plain"


def viewer_html(mesh: Mesh, *, title: str = "mesh", max_faces: int = MAX_FACES) -> str:
    """The page (a string); see the module docstring."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    colours, legend = vertex_colours(mesh)
    shown = len(f)
    if len(f):
        v, f, colours = _cluster(v, f, colours, int(max_faces))
        shown = len(f)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2 if len(v) else np.zeros(3)
    scale = float(np.abs(v - centre).max()) if len(v) else 1.0
    pos = ((v - centre) / (scale or 1.0)).astype("<f4")
    data = {
        "positions": base64.b64encode(pos.tobytes()).decode(),
        "colors": base64.b64encode(np.round(colours * 255).astype(np.uint8).tobytes()).decode(),
        "indices": base64.b64encode(f.astype("<u4").tobytes()).decode(),
    }
    caption = (f"{mesh.n_vertices:,} vertices, {mesh.n_faces:,} faces"
               + (f" (shown: {shown:,}, clustered)" if shown < mesh.n_faces else "") + f"; colour: {legend}")
    return _PAGE.replace("@TITLE@", html.escape(title)).replace("@CAPTION@", html.escape(caption)) \
        .replace("@DATA@", json.dumps(data))


def write_viewer_html(mesh: Mesh, path, *, title: str = "mesh", max_faces: int = MAX_FACES) -> None:
    """Write :func:`viewer_html` to ``path`` atomically."""
    from recon.io._atomic import atomic_write_text

    atomic_write_text(path, viewer_html(mesh, title=title, max_faces=max_faces))


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>@TITLE@</title>
<style>body{margin:0;font:14px sans-serif;background:#f4f4f4}canvas{display:block;width:100vw;height:92vh}
p{margin:6px 10px;color:#333}</style></head>
<body><canvas id="c"></canvas><p><b>@TITLE@</b> &mdash; @CAPTION@. Drag to turn, wheel to zoom, double-click to reset.</p>
<script>
const D = @DATA@;
function dec(s, T) { const b = atob(s), u = new Uint8Array(b.length); for (let i = 0; i < b.length; i++) u[i] = b.charCodeAt(i); return new T(u.buffer); }
const P = dec(D.positions, Float32Array), C = dec(D.colors, Uint8Array), I = dec(D.indices, Uint32Array);
const N = new Float32Array(P.length);
for (let t = 0; t < I.length; t += 3) {
  const a = 3 * I[t], b = 3 * I[t + 1], c = 3 * I[t + 2];
  const ux = P[b] - P[a], uy = P[b + 1] - P[a + 1], uz = P[b + 2] - P[a + 2];
  const vx = P[c] - P[a], vy = P[c + 1] - P[a + 1], vz = P[c + 2] - P[a + 2];
  const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
  for (const k of [a, b, c]) { N[k] += nx; N[k + 1] += ny; N[k + 2] += nz; }
}
const cv = document.getElementById('c');
const gl = cv.getContext('webgl', {antialias: true});
if (!gl) { document.body.insertAdjacentHTML('afterbegin', '<p>This browser has no WebGL.</p>'); }
gl.getExtension('OES_element_index_uint');
function sh(type, src) { const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s); return s; }
const prog = gl.createProgram();
gl.attachShader(prog, sh(gl.VERTEX_SHADER, `attribute vec3 p; attribute vec3 n; attribute vec3 c;
uniform mat4 m; uniform float z; varying vec3 vc; varying vec3 vn;
void main() { vec4 q = m * vec4(p, 1.0); vn = mat3(m) * n; vc = c; gl_Position = vec4(q.xy * z, -q.z * 0.5, 1.0); }`));
gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, `precision mediump float; varying vec3 vc; varying vec3 vn;
void main() { vec3 n = normalize(vn); float l = 0.35 + 0.65 * abs(dot(n, normalize(vec3(0.3, 0.4, 1.0))));
gl_FragColor = vec4(vc * l, 1.0); }`));
gl.linkProgram(prog); gl.useProgram(prog);
function buf(data, name, size, norm) {
  const b = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, b); gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
  const loc = gl.getAttribLocation(prog, name); gl.enableVertexAttribArray(loc);
  gl.vertexAttribPointer(loc, size, data instanceof Uint8Array ? gl.UNSIGNED_BYTE : gl.FLOAT, norm, 0, 0);
}
buf(P, 'p', 3, false); buf(N, 'n', 3, false); buf(C, 'c', 3, true);
const ib = gl.createBuffer(); gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib); gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, I, gl.STATIC_DRAW);
let yaw = 0.6, pitch = 0.35, zoom = 0.8, drag = null;
function draw() {
  const w = cv.clientWidth, h = cv.clientHeight; cv.width = w; cv.height = h; gl.viewport(0, 0, w, h);
  gl.clearColor(0.96, 0.96, 0.96, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT); gl.enable(gl.DEPTH_TEST);
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch), a = h / w;
  const m = [cy * a, sy * sp, -sy * cp, 0,  0, cp, sp, 0,  sy * a, -cy * sp, cy * cp, 0,  0, 0, 0, 1];
  gl.uniformMatrix4fv(gl.getUniformLocation(prog, 'm'), false, m); gl.uniform1f(gl.getUniformLocation(prog, 'z'), zoom);
  gl.drawElements(gl.TRIANGLES, I.length, gl.UNSIGNED_INT, 0);
}
cv.onmousedown = e => { drag = [e.clientX, e.clientY]; };
window.onmouseup = () => { drag = null; };
window.onmousemove = e => { if (!drag) return; yaw += (e.clientX - drag[0]) * 0.01; pitch += (e.clientY - drag[1]) * 0.01; drag = [e.clientX, e.clientY]; draw(); };
cv.onwheel = e => { e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); draw(); };
cv.ondblclick = () => { yaw = 0.6; pitch = 0.35; zoom = 0.8; draw(); };
window.onresize = draw; draw();
</script></body></html>
"""
