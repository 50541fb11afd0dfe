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


MAX_LINE = 1 << 16  # a .conf line is a path and seven numbers


def parse_conf(path: str, *, allow_outside_conf: bool = False, with_lines: bool = False) -> list[tuple]:
    """Scans of a ``.conf`` file as ``(scan path, rotation (3,3), translation (3,))``.

    The returned rotation already includes the transpose: aligned = points @ rotation.T + t.
    Relative scan paths resolve against the ``.conf`` file's folder (after its own links).

    Confinement: a scan that resolves (symbolic links, ``..``, absolute paths) outside that
    folder is refused (`InvalidInputError`, naming the ``.conf`` and the line, not the target)
    unless ``allow_outside_conf``.  A scan named twice (same resolved file) is refused either way:
    a ``.conf`` lists each scan once, and one repeated thousands of times would read it thousands
    of times.  A scan that exists but is not a regular file (a device, FIFO) is refused too.
    ``with_lines`` adds each scan's line number as a fourth item.  Errors never quote the file.
    """
    import os
    import stat

    folder = Path(path).resolve().parent
    scans = []
    seen: dict[Path, int] = {}
    with open(path, "rb") as fh:
        lineno = 0
        while True:
            raw = fh.readline(MAX_LINE + 1)
            if not raw:
                break
            lineno += 1
            if len(raw) > MAX_LINE:
                raise InvalidInputError(f"{path}: line {lineno} is longer than {MAX_LINE} bytes: not a .conf file")
            tok = raw.decode("latin-1").split()
            if not tok or tok[0].startswith("#") or tok[0] == "camera":
                continue
            if tok[0] != "bmesh":
                raise InvalidInputError(f"{path}: line {lineno}: expected a 'camera' or 'bmesh' line")
            if len(tok) != 9:
                raise InvalidInputError(
                    f"{path}: line {lineno}: expected 'bmesh FILE tx ty tz qx qy qz qw' (9 fields), got {len(tok)}"
                )
            try:
                t = np.array(tok[2:5], dtype=np.float64)
                q = np.array(tok[5:9], dtype=np.float64)
            except ValueError:
                raise InvalidInputError(f"{path}: line {lineno}: expected 7 numbers after the scan name (tx ty tz qx qy qz qw)") from None
            if not np.all(np.isfinite(t)):
                raise InvalidInputError(f"{path}: line {lineno}: the translation is not finite")
            if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
                raise InvalidInputError(f"{path}: line {lineno}: the quaternion is zero or not finite")
            if "\0" in tok[1]:
                raise InvalidInputError(f"{path}: line {lineno}: the scan's name holds a NUL byte")
            scan = Path(tok[1])
            if not scan.is_absolute():
                scan = folder / scan
            try:
                target = scan.resolve()
            except (OSError, RuntimeError, ValueError):  # a symbolic-link loop
                raise InvalidInputError(f"{path}: line {lineno}: the scan's path does not resolve (a loop of links)") from None
            if not allow_outside_conf and not target.is_relative_to(folder):
                raise InvalidInputError(
                    f"{path}: line {lineno}: the scan lies outside the .conf's folder {folder} (after links and "
                    f"'..'); refused unless allowed (--allow-outside-conf, input.allow_outside_conf)"
                )
            if target in seen:
                raise InvalidInputError(
                    f"{path}: line {lineno}: names the same scan as line {seen[target]}; each scan may be listed once"
                )
            seen[target] = lineno
            try:
                mode = os.stat(target).st_mode
            except OSError:
                mode = None  # missing or unreadable: read_points says which
            if mode is not None and not stat.S_ISREG(mode):
                raise InvalidInputError(f"{path}: line {lineno}: the scan is not a regular file (a folder, device or FIFO)")
            rot = quaternion_matrix(q).T
            scans.append((scan, rot, t, lineno) if with_lines else (scan, rot, t))
    if not scans:
        raise InvalidInputError(f"{path}: no 'bmesh' lines: a .conf file needs at least one scan")
    return scans
