"""The marching-cubes case table, derived from the 14 canonical cube configurations.

This is the only module that spells out the cube's corner, edge and face
numbering; everything else asks it.

Numbering
---------
* corner ``c`` (0..7) sits at offset ``((c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1)``
  along axes 0, 1, 2 from the cell's lowest grid point.
* edge ``e`` (0..11) runs along axis ``a = e // 4``; with ``(p, q)`` the other two
  axes in increasing order, its lower corner has offset ``r & 1`` along ``p`` and
  ``r >> 1`` along ``q``, where ``r = e % 4`` (the upper corner adds 1 along ``a``).
* face ``f`` (0..5) is the side ``s = f % 2`` (0 low, 1 high) across axis ``f // 2``.
* configuration (case index) ``config``: bit ``c`` is set when corner ``c`` is
  *inside*, i.e. its value is strictly below the level.  A value equal to the
  level (and ``-0.0`` against ``0.0``) is outside.

Derivation
----------
``CANONICAL_CORNERS`` lists Lorensen and Cline's 14 non-empty configurations
plus the empty one, as corner sets.  Each canonical case is triangulated from
its face segments (:func:`_triangulate`): on every cube face the crossing
points are joined by segments, traced into closed loops over the cube's
surface, and each loop is split into triangles.  A face with two diagonally
opposite inside corners is *ambiguous*; there the rule is always **the inside
corners are separated** (each inside corner is cut off alone).  The rule only
looks at one face's four corners, so two cells that share a face draw the same
segments on it.

Every configuration is a canonical one moved by one of the cube's 48 symmetries
(rotations first, then reflections), possibly complemented (inside and outside
swapped).  Case 14 is the mirror image of case 11, so with reflections in the
group :func:`canonical_case` never returns it (case 11 plus a reflection comes
first); it stays listed to keep Lorensen's numbering.  Complementing turns "inside separated" into "outside separated", so
the complemented use of a canonical case takes the triangulation of that case
under the opposite rule -- this is where plain complement of Lorensen's table
cracks, and why each canonical case here has the two variants ``rule="inside"``
and ``rule="outside"`` (identical for the cases without ambiguous faces).  A
reflection or a complement flips the winding.

Triangles are wound so that ``(b - a) x (c - a)`` points toward increasing
values (out of an inside region).  Loops are triangulated with no diagonal
joining two crossing points of one face unless they are a segment of it, so a
diagonal is never shared by two cells.

The per-configuration table is exposed as flat arrays for the kernels,
``CASE_NTRI`` (256,) and ``CASE_TRIS`` (256, 3 * MAX_TRIS) of edge numbers (-1
padded), built once by :func:`case_table` (``functools.cache``).
"""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np

#: offset of corner c along axes 0, 1, 2
CORNER_OFFSETS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64)


def _other_axes(axis: int) -> tuple[int, int]:
    p, q = (a for a in range(3) if a != axis)
    return p, q


def _corner(offset) -> int:
    return int(offset[0]) | (int(offset[1]) << 1) | (int(offset[2]) << 2)


def _edge_corners(e: int) -> tuple[int, int]:
    a, r = divmod(e, 4)
    p, q = _other_axes(a)
    off = [0, 0, 0]
    off[p], off[q] = r & 1, r >> 1
    lo = _corner(off)
    return lo, lo | (1 << a)


#: (12, 2) lower and upper corner of each edge
EDGE_CORNERS = np.array([_edge_corners(e) for e in range(12)], dtype=np.int64)
#: (12,) axis each edge runs along
EDGE_AXIS = np.arange(12, dtype=np.int64) // 4
_EDGE_OF_PAIR = {frozenset(map(int, EDGE_CORNERS[e])): e for e in range(12)}


def edge_between(c0: int, c1: int) -> int:
    """Edge number joining corners ``c0`` and ``c1`` (which differ in one bit)."""
    return _EDGE_OF_PAIR[frozenset((c0, c1))]


def _face_ring(f: int) -> tuple[int, ...]:
    """The four corners of face ``f`` counter-clockwise seen from outside the cube."""
    a, s = divmod(f, 2)
    p, q = _other_axes(a)
    ring = []
    for u, v in ((0, 0), (1, 0), (1, 1), (0, 1)):
        off = [0, 0, 0]
        off[a], off[p], off[q] = s, u, v
        ring.append(_corner(off))
    # (u, v) order above is counter-clockwise about e_p x e_q; the outward normal is s ? +e_a : -e_a
    e_p, e_q = np.eye(3)[p], np.eye(3)[q]
    outward = np.eye(3)[a] * (1 if s else -1)
    if np.dot(np.cross(e_p, e_q), outward) < 0:
        ring.reverse()
    return tuple(ring)


#: (6, 4) corners of each face, counter-clockwise seen from outside
FACE_CORNERS = np.array([_face_ring(f) for f in range(6)], dtype=np.int64)
#: (6, 4) edges of each face, edge t joins ring corners t and t + 1
FACE_EDGES = np.array(
    [[edge_between(int(r[t]), int(r[(t + 1) % 4])) for t in range(4)] for r in FACE_CORNERS], dtype=np.int64
)
_EDGE_FACES = [frozenset(f for f in range(6) if e in FACE_EDGES[f]) for e in range(12)]

#: Lorensen and Cline's canonical configurations 0..14, as sets of inside corners
CANONICAL_CORNERS: tuple[frozenset[int], ...] = tuple(
    frozenset(s)
    for s in (
        (),  # 0: empty
        (0,),  # 1: one corner
        (0, 1),  # 2: one edge
        (0, 3),  # 3: two corners across a face diagonal (one ambiguous face)
        (0, 7),  # 4: two corners across the body diagonal
        (0, 1, 2),  # 5: three corners of a face
        (0, 1, 7),  # 6: an edge and the far corner
        (1, 2, 4),  # 7: three corners pairwise across face diagonals
        (0, 1, 2, 3),  # 8: a whole face
        (0, 1, 2, 4),  # 9: a corner and its three neighbours
        (0, 1, 6, 7),  # 10: two opposite edges
        (0, 1, 3, 7),  # 11: a chain of three edges along axes 0, 1, 2
        (0, 1, 2, 7),  # 12: three corners of a face and the far corner
        (0, 3, 5, 6),  # 13: four corners pairwise across face diagonals
        (0, 1, 2, 6),  # 14: the mirror image of 11
    )
)
N_CANONICAL = len(CANONICAL_CORNERS)


def config_of(corners) -> int:
    """Configuration (8-bit case index) whose inside corners are ``corners``."""
    return sum(1 << c for c in corners)


def corners_of(config: int) -> frozenset[int]:
    """Inside corners of a configuration."""
    return frozenset(c for c in range(8) if config >> c & 1)


# ---------------------------------------------------------------- symmetries


@cache
def symmetries() -> tuple[tuple[tuple[int, ...], tuple[int, ...], bool], ...]:
    """The cube's 48 symmetries as ``(corner_map, edge_map, is_reflection)``.

    A symmetry permutes the axes and flips some of them: corner offset ``x``
    goes to ``y[a] = x[perm[a]] ^ flip[a]``.  The 24 rotations come first
    (identity first), then the 24 reflections.
    """
    out = []
    for perm in itertools.permutations(range(3)):
        sign = np.linalg.det(np.eye(3)[list(perm)])
        for flip in itertools.product((0, 1), repeat=3):
            det = sign * (-1) ** sum(flip)
            cmap = tuple(_corner([CORNER_OFFSETS[c][perm[a]] ^ flip[a] for a in range(3)]) for c in range(8))
            emap = tuple(edge_between(cmap[EDGE_CORNERS[e][0]], cmap[EDGE_CORNERS[e][1]]) for e in range(12))
            out.append((cmap, emap, bool(det < 0)))
    out.sort(key=lambda s: s[2])  # stable: rotations (in generation order) before reflections
    assert out[0][0] == tuple(range(8))
    return tuple(out)


def apply_symmetry(config: int, sym: int) -> int:
    """Configuration ``config`` moved by symmetry number ``sym``."""
    cmap = symmetries()[sym][0]
    return config_of(cmap[c] for c in corners_of(config))


@cache
def _canonical_lookup() -> tuple[tuple[int, int, bool], ...]:
    found: dict[int, tuple[int, int, bool]] = {}
    for case, corners in enumerate(CANONICAL_CORNERS):
        base = config_of(corners)
        for complemented in (False, True):
            for sym in range(len(symmetries())):
                config = apply_symmetry(base, sym)
                if complemented:
                    config ^= 0xFF
                found.setdefault(config, (case, sym, complemented))
    assert len(found) == 256
    return tuple(found[c] for c in range(256))


def canonical_case(config: int) -> tuple[int, int, bool]:
    """``(case, symmetry, complemented)`` such that moving canonical ``case`` by
    ``symmetry`` (and complementing it when ``complemented``) gives ``config``.

    The lowest case number wins, then the uncomplemented form, then the lowest
    symmetry number (rotations before reflections).
    """
    if not 0 <= int(config) < 256:
        raise ValueError(f"config must be in 0..255, got {config}")
    return _canonical_lookup()[int(config)]


# ------------------------------------------------------------ triangulation


def face_segments_by_rule(config: int, f: int, rule: str = "inside") -> list[tuple[int, int]]:
    """Directed segments ``(edge_from, edge_to)`` that configuration ``config``
    draws on face ``f`` under the ambiguous-face ``rule`` ("inside": inside
    corners separated, "outside": outside corners separated).

    Walking the face counter-clockwise seen from outside, a segment runs from a
    crossing entering the inside to a crossing leaving it, so the surface's
    boundary turns counter-clockwise about the normal toward increasing values.
    """
    ring = FACE_CORNERS[f]
    inside = [bool(config >> int(c) & 1) for c in ring]
    crossings = []  # (edge, entering) in counter-clockwise order
    for t in range(4):
        if inside[t] != inside[(t + 1) % 4]:
            crossings.append((int(FACE_EDGES[f][t]), inside[(t + 1) % 4]))
    n = len(crossings)
    segments = []
    for pos, (edge, entering) in enumerate(crossings):
        if not entering:
            continue
        if n == 2 or rule == "inside":
            partner = crossings[(pos + 1) % n]  # the next exit: this inside run stays alone
        else:
            partner = crossings[(pos - 1) % n]  # the previous exit: the inside runs join
        segments.append((edge, partner[0]))
    return segments


def _forbidden_pairs(seg_by_face) -> set[frozenset[int]]:
    """Pairs of crossing edges on a common face that are not a segment of it:
    a triangle side there would lie in the face and could be drawn by the
    neighbouring cell too."""
    bad = set()
    for f, segs in enumerate(seg_by_face):
        on_face = sorted({e for s in segs for e in s})
        seg_set = {frozenset(s) for s in segs}
        for a, b in itertools.combinations(on_face, 2):
            if frozenset((a, b)) not in seg_set:
                bad.add(frozenset((a, b)))
    return bad


def _triangulate_loop(loop: list[int], bad: set[frozenset[int]]) -> list[tuple[int, int, int]] | None:
    """Triangles (in loop order) covering polygon ``loop`` with no side in ``bad``."""
    n = len(loop)
    if n < 3:
        return None
    if n == 3:
        return [tuple(loop)]
    first, last = loop[0], loop[-1]
    for apex in range(1, n - 1):  # the triangle on side (last, first)
        if apex != 1 and frozenset((first, loop[apex])) in bad:
            continue
        if apex != n - 2 and frozenset((loop[apex], last)) in bad:
            continue
        left = [] if apex == 1 else _triangulate_loop(loop[: apex + 1], bad)
        right = [] if apex == n - 2 else _triangulate_loop(loop[apex:], bad)
        if left is None or right is None:
            continue
        return [(first, loop[apex], last)] + left + right
    return None


def _triangulate(config: int, rule: str) -> tuple[tuple[int, int, int], ...]:
    """Triangles (edge triples) of ``config`` from its face segments under ``rule``."""
    seg_by_face = [face_segments_by_rule(config, f, rule) for f in range(6)]
    succ: dict[int, int] = {}
    for segs in seg_by_face:
        for a, b in segs:
            assert a not in succ, "a crossing starts two segments"
            succ[a] = b
    bad = _forbidden_pairs(seg_by_face)
    tris: list[tuple[int, int, int]] = []
    todo = sorted(succ)
    seen: set[int] = set()
    for start in todo:
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        while succ[loop[-1]] != start:
            loop.append(succ[loop[-1]])
            seen.add(loop[-1])
        # try every rotation of the loop so a valid triangulation is found if any exists
        for shift in range(len(loop)):
            t = _triangulate_loop(loop[shift:] + loop[:shift], bad)
            if t is not None:
                break
        else:
            raise AssertionError(f"config {config}: loop {loop} has no triangulation without face diagonals")
        tris.extend(t)
    return tuple(tris)


@cache
def canonical_triangles(case: int, rule: str = "inside") -> tuple[tuple[int, int, int], ...]:
    """Triangles (edge triples) of canonical ``case`` under ambiguous-face ``rule``."""
    if rule not in ("inside", "outside"):
        raise ValueError(f"rule must be 'inside' or 'outside', got {rule!r}")
    return _triangulate(config_of(CANONICAL_CORNERS[case]), rule)


@cache
def config_triangles(config: int) -> tuple[tuple[int, int, int], ...]:
    """Triangles (edge triples) of any configuration, moved from its canonical case."""
    case, sym, complemented = canonical_case(config)
    _, emap, reflection = symmetries()[sym]
    tris = []
    for a, b, c in canonical_triangles(case, "outside" if complemented else "inside"):
        a, b, c = emap[a], emap[b], emap[c]
        tris.append((a, c, b) if reflection != complemented else (a, b, c))
    return tuple(tris)


def face_segments(config: int, f: int) -> frozenset[tuple[int, int]]:
    """Directed triangle sides of the table entry of ``config`` lying on face ``f``
    (both ends on edges of the face), read from the table itself."""
    on_face = set(int(e) for e in FACE_EDGES[f])
    out = set()
    for tri in config_triangles(config):
        for k in range(3):
            a, b = tri[k], tri[(k + 1) % 3]
            if a in on_face and b in on_face:
                out.add((a, b))
    return frozenset(out)


@cache
def case_table() -> tuple[np.ndarray, np.ndarray]:
    """``(case_ntri, case_tris)``: (256,) int64 triangle counts and (256, 3 * MAX_TRIS)
    int64 edge numbers, -1 padded, read-only."""
    tris = [config_triangles(c) for c in range(256)]
    max_tris = max(len(t) for t in tris)
    ntri = np.array([len(t) for t in tris], dtype=np.int64)
    flat = np.full((256, 3 * max_tris), -1, dtype=np.int64)
    for c, t in enumerate(tris):
        if t:
            flat[c, : 3 * len(t)] = np.array(t, dtype=np.int64).ravel()
    ntri.setflags(write=False)
    flat.setflags(write=False)
    return ntri, flat


def edge_faces(e: int) -> frozenset[int]:
    """The two faces edge ``e`` lies on."""
    return _EDGE_FACES[e]
