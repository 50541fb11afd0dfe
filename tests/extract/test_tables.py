"""The case table against its invariants, exhaustively over all 256 configurations."""

from __future__ import annotations

import numpy as np
import pytest

from recon.extract import tables as T
from recon.extract.marching_cubes import marching_cubes

from ._edges import edge_check


def test_symmetries_are_the_48_of_the_cube():
    syms = T.symmetries()
    assert len(syms) == 48
    assert len({s[0] for s in syms}) == 48
    assert sum(s[2] for s in syms) == 24
    assert syms[0][0] == tuple(range(8))
    for cmap, emap, _ in syms:
        # a symmetry keeps adjacency: edges go to edges
        for e in range(12):
            a, b = T.EDGE_CORNERS[emap[e]]
            assert {a, b} == {cmap[T.EDGE_CORNERS[e][0]], cmap[T.EDGE_CORNERS[e][1]]}


@pytest.mark.parametrize("config", range(256))
def test_every_configuration_maps_back_to_its_canonical_case(config):
    case, sym, complemented = T.canonical_case(config)
    moved = T.apply_symmetry(T.config_of(T.CANONICAL_CORNERS[case]), sym)
    assert (moved ^ 0xFF if complemented else moved) == config
    assert len(T.CANONICAL_CORNERS[case]) <= 4


def test_canonical_cases_are_distinct_under_rotation_and_complement():
    rotations = [s for s in range(48) if not T.symmetries()[s][2]]
    orbits = []
    for corners in T.CANONICAL_CORNERS:
        base = T.config_of(corners)
        orbit = {T.apply_symmetry(base, s) for s in rotations}
        orbits.append(orbit | {c ^ 0xFF for c in orbit})
    for a in range(len(orbits)):
        for b in range(a + 1, len(orbits)):
            assert not orbits[a] & orbits[b], (a, b)
    assert set().union(*orbits) == set(range(256))
    # with reflections as well, case 14 is the mirror image of case 11
    mirror = {T.apply_symmetry(T.config_of(T.CANONICAL_CORNERS[11]), s) for s in range(48)}
    assert T.config_of(T.CANONICAL_CORNERS[14]) in mirror


def test_table_arrays_match_the_triangle_lists():
    ntri, flat = T.case_table()
    assert ntri.shape == (256,) and flat.shape[0] == 256
    assert ntri[0] == 0 and ntri[255] == 0
    for c in range(256):
        tris = T.config_triangles(c)
        assert ntri[c] == len(tris)
        assert flat[c, : 3 * len(tris)].tolist() == [e for t in tris for e in t]
        assert np.all(flat[c, 3 * len(tris) :] == -1)
        crossing = {e for e in range(12) if (c >> T.EDGE_CORNERS[e][0] & 1) != (c >> T.EDGE_CORNERS[e][1] & 1)}
        assert {e for t in tris for e in t} == crossing  # every crossing edge, and only those


@pytest.mark.parametrize("config", range(256))
def test_table_draws_the_rule_segments_on_every_face(config):
    # the triangle sides lying on a face are exactly the face rule's segments
    # (so no triangle diagonal lies in a face, where a neighbour could draw it too)
    for f in range(6):
        assert T.face_segments(config, f) == frozenset(T.face_segments_by_rule(config, f, "inside"))


def _shift(c: int, axis: int) -> int:
    return c ^ (1 << axis)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_face_adjacent_configurations_agree_on_the_shared_face(axis):
    lo_face, hi_face = 2 * axis, 2 * axis + 1
    shared = [int(c) for c in T.FACE_CORNERS[hi_face]]  # corners of the lower cell's high face
    edge_up = {}  # edge of the lower cell's high face -> the same grid edge in the upper cell
    for e in T.FACE_EDGES[hi_face]:
        a, b = (int(x) for x in T.EDGE_CORNERS[e])
        edge_up[int(e)] = T.edge_between(_shift(a, axis), _shift(b, axis))
    segs_hi = [T.face_segments(c, hi_face) for c in range(256)]
    segs_lo = [T.face_segments(c, lo_face) for c in range(256)]
    pairs = 0
    for lower in range(256):
        key = [lower >> c & 1 for c in shared]
        for upper in range(256):
            if [upper >> _shift(c, axis) & 1 for c in shared] != key:
                continue  # not face-adjacent: they disagree on a shared corner
            pairs += 1
            # the same segments, drawn in opposite directions by the two cells
            mapped = {(edge_up[b], edge_up[a]) for a, b in segs_hi[lower]}
            assert mapped == set(segs_lo[upper]), (lower, upper)
    assert pairs == 256 * 16


@pytest.mark.parametrize("config", range(256))
def test_single_cell_with_outside_border_is_closed(config):
    vol = np.ones((4, 4, 4))
    for c in T.corners_of(config):
        vol[tuple(1 + T.CORNER_OFFSETS[c])] = -1.0
    if config == 0:
        return  # nothing inside: covered by the no-surface tests
    mesh = marching_cubes(vol, 0.0)
    check = edge_check(mesh.faces, mesh.n_vertices)
    assert check["closed_oriented"], check
    assert check["nonmanifold_vertices"] == 0 and check["unreferenced_vertices"] == 0
    # each component is a sphere around an inside region: enclosed volume positive
    v = mesh.vertices[mesh.faces]
    assert np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6 > 0
    assert check["euler"] % 2 == 0 and check["euler"] > 0
