"""scanalyze ``.conf`` multi-scan alignment files (as shipped with the Stanford range scans).

Format::

    camera tx ty tz qx qy qz qw        (ignored: the viewer's camera)
    bmesh FILE tx ty tz qx qy qz qw    (one line per scan)

Convention, established on ``stanford_bunny/scans/bun3.conf`` against ``bun_zipper_res2.ply``
(tests/io/test_points_real.py checks it): with ``R`` the rotation of the unit quaternion
``(qx, qy, qz, qw)`` (scalar last), a scan point ``p`` in its own frame lands at
``R.T @ p + t`` in the common frame.  The other three candidates (``R @ p + t``,
``R.T @ (p + t)``, ``R.T @ p - t``) leave bun045 25-70 mm off bun000; this one overlaps it with a
median gap of 0.33 mm.  Cyberware scanners look from +z of each scan's own frame, so the
scan's viewing direction (surface -> sensor) in the common frame is ``R.T @ (0, 0, 1)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.errors import InvalidInputError


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of the quaternion ``(qx, qy, qz, qw)``, normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def parse_conf(path: str) -> list[tuple[Path, np.ndarray, np.ndarray]]:
    """Scans of a ``.conf`` file as ``(scan path, rotation (3,3), translation (3,))``.

    The returned rotation already includes the transpose: aligned = points @ rotation.T + t.
    Relative scan paths resolve against the ``.conf`` file's folder.
    """
    folder = Path(path).resolve().parent
    scans = []
    with open(path, "r", encoding="latin-1") as fh:
        for lineno, line in enumerate(fh, start=1):
            tok = line.split()
            if not tok or tok[0].startswith("#") or tok[0] == "camera":
                continue
            if tok[0] != "bmesh":
                raise InvalidInputError(f"{path}: line {lineno}: expected 'camera' or 'bmesh', got {tok[0]!r}")
            if len(tok) != 9:
                raise InvalidInputError(
                    f"{path}: line {lineno}: expected 'bmesh FILE tx ty tz qx qy qz qw' (9 fields), got {len(tok)}"
                )
            try:
                t = np.array(tok[2:5], dtype=np.float64)
                q = np.array(tok[5:9], dtype=np.float64)
            except ValueError:
                raise InvalidInputError(f"{path}: line {lineno}: non-numeric pose {tok[2:]}") from None
            if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
                raise InvalidInputError(f"{path}: line {lineno}: quaternion {tok[5:9]} is zero or not finite")
            scan = Path(tok[1])
            if not scan.is_absolute():
                scan = folder / scan
            scans.append((scan, quaternion_matrix(q).T, t))
    if not scans:
        raise InvalidInputError(f"{path}: no 'bmesh' lines: a .conf file needs at least one scan")
    return scans
