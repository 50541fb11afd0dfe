"""Marching cubes: recon against scikit-image (lewiner, lorensen) and VTK flying edges.

Sphere and gyroid fields, float32, at each size; median of ``--repeats`` runs
each, all in one run of this script, then the ratios.

A second table is the band-limited case, the grids the pipeline makes: the same
fields with NaN beyond ``--band`` voxels of the surface (the field's value over
its gradient's bound).  recon extracts the NaN grid (its kept path) and the same
grid with every NaN replaced by a large value of the field's sign (its unmasked
path), VTK flying edges the latter; same triangles on the band's cells.  VTK's vtkImageData is
built once per field outside the timing: only ``Update()`` is timed.  recon's
numba kernels are compiled (warmed up) before timing.  Extra memory of recon is
numpy's tracemalloc peak during the call (every large buffer recon allocates is
a numpy array) minus the output's own size.

    .venv/bin/python benchmarks/bench_marching_cubes.py --sizes 128,256,512 --repeats 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import tracemalloc

import numpy as np


def make_field(name: str, n: int) -> np.ndarray:
    """(n, n, n) float32 field on [-1, 1]^3, built slice by slice to keep memory low."""
    x = np.linspace(-1.0, 1.0, n, dtype=np.float32)
    out = np.empty((n, n, n), dtype=np.float32)
    Y, Z = np.meshgrid(x, x, indexing="ij")
    for i in range(n):
        X = x[i]
        if name == "sphere":
            out[i] = np.sqrt(X * X + Y * Y + Z * Z) - 0.8
        else:  # gyroid, about 6 periods across the box
            w = np.float32(6 * np.pi)
            out[i] = (
                np.sin(w * X) * np.cos(w * Y) + np.sin(w * Y) * np.cos(w * Z) + np.sin(w * Z) * np.cos(w * X)
            )
    return out


def band_limit(vol: np.ndarray, name: str, band_voxels: float) -> tuple[np.ndarray, np.ndarray]:
    """(NaN beyond the band, the same with NaN replaced by +-1e6 of the field's sign)."""
    n = vol.shape[0]
    h = 2.0 / (n - 1)
    grad = 1.0 if name == "sphere" else 6 * np.pi * np.sqrt(2.0)  # bound of |grad| (gyroid: 6 pi sqrt 2)
    limit = np.float32(band_voxels * h * grad)
    banded = vol.copy()
    filled = vol.copy()
    for i in range(n):  # slice by slice: no full-size temporaries
        out = np.abs(vol[i]) > limit
        banded[i][out] = np.nan
        filled[i][out] = np.where(vol[i][out] < 0, np.float32(-1e6), np.float32(1e6))
    return banded, filled


def median_time(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def vtk_contour(vol: np.ndarray):
    import vtk
    from vtk.util import numpy_support

    img = vtk.vtkImageData()
    n0, n1, n2 = vol.shape
    img.SetDimensions(n2, n1, n0)  # VTK x is the fastest axis: axis 2 here
    arr = numpy_support.numpy_to_vtk(vol.ravel(), deep=False, array_type=vtk.VTK_FLOAT)
    img.GetPointData().SetScalars(arr)
    fe = vtk.vtkFlyingEdges3D()
    fe.SetInputData(img)
    fe.SetValue(0, 0.0)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()

    def run():
        fe.Modified()
        fe.Update()
        return fe.GetOutput().GetNumberOfPolys()

    return run, arr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="128,256,512", help="comma-separated grid sizes (default 128,256,512)")
    ap.add_argument("--repeats", type=int, default=5, help="runs per timing, median reported (default 5)")
    ap.add_argument("--band", type=float, default=3.0, help="band half-width in voxels of the band-limited table (default 3)")
    ap.add_argument("--skip-skimage-above", type=int, default=10**9, help="skip scikit-image above this size")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]

    import numba
    import skimage.measure

    from recon.extract.marching_cubes import marching_cubes

    marching_cubes(make_field("sphere", 16))  # compile / load the kernels
    print(f"numba threads: {numba.get_num_threads()}; load average (1, 5, 15 min): {os.getloadavg()}")
    header = (
        f"{'field':7} {'n':>4} {'faces':>9} {'recon s':>8} {'vtk_fe s':>8} {'lewiner s':>9} {'lorensen s':>10}"
        f" {'r/vtk':>6} {'r/lew':>6} {'r/lor':>6} {'extra MB':>8} {'out MB':>7} {'extra/out':>9}"
    )
    print(header)
    for n in sizes:
        for name in ("sphere", "gyroid"):
            vol = make_field(name, n)
            t_ours, mesh = median_time(lambda: marching_cubes(vol, 0.0), args.repeats)
            out_bytes = mesh.vertices.nbytes + mesh.faces.nbytes
            del mesh
            tracemalloc.start()
            mesh = marching_cubes(vol, 0.0)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            extra = peak - out_bytes
            run_vtk, _keep = vtk_contour(vol)
            run_vtk()
            t_vtk, vtk_faces = median_time(run_vtk, args.repeats)
            if n <= args.skip_skimage_above:
                t_lew, _ = median_time(lambda: skimage.measure.marching_cubes(vol, 0.0, method="lewiner"), args.repeats)
                t_lor, _ = median_time(
                    lambda: skimage.measure.marching_cubes(vol, 0.0, method="lorensen"), args.repeats
                )
            else:
                t_lew = t_lor = float("nan")
            print(
                f"{name:7} {n:4d} {mesh.n_faces:9d} {t_ours:8.3f} {t_vtk:8.3f} {t_lew:9.3f} {t_lor:10.3f}"
                f" {t_ours / t_vtk:6.2f} {t_ours / t_lew:6.2f} {t_ours / t_lor:6.2f}"
                f" {extra / 2**20:8.1f} {out_bytes / 2**20:7.1f} {extra / out_bytes:9.2f}",
                flush=True,
            )
            if vtk_faces != mesh.n_faces:
                print(f"        (VTK made {vtk_faces} triangles)")
            del vol, mesh, _keep
    print()
    print(f"band-limited grids: NaN beyond {args.band:g} voxels of the surface; 'filled' = NaN replaced by +-1e6")
    print(
        f"{'field':7} {'n':>4} {'band %':>6} {'faces':>9} {'nan s':>7} {'filled s':>8} {'vtk_fe s':>8}"
        f" {'nan/fill':>8} {'nan/vtk':>7}"
    )
    for n in sizes:
        for name in ("sphere", "gyroid"):
            banded, filled = band_limit(make_field(name, n), name, args.band)
            finite = float(np.isfinite(banded).mean()) * 100
            t_nan, mesh = median_time(lambda: marching_cubes(banded, 0.0), args.repeats)
            t_fill, full = median_time(lambda: marching_cubes(filled, 0.0), args.repeats)
            run_vtk, _keep = vtk_contour(filled)
            run_vtk()
            t_vtk, vtk_faces = median_time(run_vtk, args.repeats)
            print(
                f"{name:7} {n:4d} {finite:6.1f} {mesh.n_faces:9d} {t_nan:7.3f} {t_fill:8.3f} {t_vtk:8.3f}"
                f" {t_nan / t_fill:8.2f} {t_nan / t_vtk:7.2f}",
                flush=True,
            )
            if full.n_faces != mesh.n_faces or vtk_faces != mesh.n_faces:
                print(f"        (filled: {full.n_faces} triangles, VTK: {vtk_faces})")
            del banded, filled, mesh, full, _keep
    print("ratios: recon time / peer time (below 1: recon faster); extra = recon's peak allocation minus its output")
    print(f"load average at the end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
