"""The array kernels give numpy's own results, bit for bit."""

import numpy as np
import pytest

from recon import _arrays


@pytest.mark.parametrize("case", ["u63", "small", "u40", "pile", "zeros", "repeats", "int64", "sorted", "reversed",
                                  "negative", "u64"])
def test_argsort_stable_is_numpys_stable_argsort(case):
    rng = np.random.default_rng(3)
    keys = {
        "u63": lambda: rng.integers(0, 2**63, 50_000, dtype=np.uint64),
        "small": lambda: rng.integers(0, 50, 50_000),
        "u40": lambda: rng.integers(0, 2**40, 50_000),
        # one far key makes the high bits of all the others equal: a long run sorted by its low bits
        "pile": lambda: np.concatenate([rng.integers(2**62, 2**62 + 1000, 5000, dtype=np.uint64),
                                        np.array([2**62 + 2**40], np.uint64)]),
        "zeros": lambda: np.zeros(10, np.int64),
        "repeats": lambda: rng.integers(0, 2**63, 1000, dtype=np.uint64).repeat(5),
        "int64": lambda: rng.integers(0, 2**62, 20_000, dtype=np.int64),
        "sorted": lambda: np.sort(rng.integers(0, 2**50, 20_000)),
        "reversed": lambda: np.sort(rng.integers(0, 2**50, 20_000))[::-1].copy(),
        "negative": lambda: rng.integers(-1000, 1000, 20_000),
        "u64": lambda: rng.integers(0, 2**64 - 1, 20_000, dtype=np.uint64, endpoint=True),
    }[case]()
    got = _arrays.argsort_stable(keys)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, np.argsort(keys, kind="stable"))


def test_rows_bounds_and_nonfinite_match_numpy():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(10_001, 3))
    idx = rng.permutation(len(a))
    np.testing.assert_array_equal(_arrays.take_rows(a, idx), a[idx])
    np.testing.assert_array_equal(_arrays.take_rows(a[:, 0].copy(), idx), a[idx, 0])
    np.testing.assert_array_equal(_arrays.put_rows(a[idx], idx), a)
    lo, hi = _arrays.bounds(a)
    np.testing.assert_array_equal(lo, a.min(axis=0))
    np.testing.assert_array_equal(hi, a.max(axis=0))
    assert _arrays.nonfinite_rows(a) == (0, -1)
    a[[7, 4000, 9000], [2, 0, 1]] = [np.nan, np.inf, -np.inf]
    a[4000, 1] = np.nan  # two in one row: counted once
    assert _arrays.nonfinite_rows(a) == (3, 7)
    assert _arrays.nonfinite_rows(np.empty((0, 3))) == (0, -1)
    none = np.empty(0, np.int64)
    assert _arrays.take_rows(a, none).shape == (0, 3)
    assert _arrays.put_rows(np.empty((0, 3)), none).shape == (0, 3)


def test_bounds_carry_nan_and_unit_rows_match_numpy():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(5000, 3)) * rng.uniform(1e-6, 1e6, (5000, 1))
    unit, length = _arrays.unit_rows(a)
    ref_len = np.linalg.norm(a, axis=1)
    np.testing.assert_array_equal(length, ref_len)
    np.testing.assert_array_equal(unit, a / ref_len[:, None])
    a[1234, 1] = np.nan
    lo, hi = _arrays.bounds(a)
    np.testing.assert_array_equal(lo, a.min(axis=0))  # nan in column 1
    np.testing.assert_array_equal(hi, a.max(axis=0))
    assert np.isnan(lo[1]) and np.isfinite(lo[[0, 2]]).all()


def test_lookup_is_the_position_in_the_keys_or_minus_one():
    from recon._arrays import lookup

    rng = np.random.default_rng(5)
    keys = rng.choice(10**7, size=50_000, replace=False)
    queries = np.concatenate([keys[rng.integers(0, len(keys), 30_000)], rng.integers(0, 10**7, 30_000),
                              [-1, 10**12]])
    got = lookup(keys, queries)
    order = np.argsort(keys)
    pos = np.minimum(np.searchsorted(keys[order], queries), len(keys) - 1)
    want = np.where(keys[order][pos] == queries, order[pos], -1)
    assert np.array_equal(got, want) and (got >= 0).sum() >= 30_000
    # any shape of queries (a kNN table), keys given sorted or not; empty keys or queries
    table = queries[:60_000].reshape(-1, 6)
    assert np.array_equal(lookup(keys, table), want[:60_000].reshape(-1, 6))
    assert np.array_equal(lookup(np.sort(keys), queries[:10]), np.where(want[:10] >= 0, pos[:10], -1))
    assert lookup(np.zeros(0, np.int64), [3, 4]).tolist() == [-1, -1] and lookup(keys, []).shape == (0,)
    with pytest.raises(ValueError):
        lookup([-2, 3], [3])
    # one table built once answers several sets of queries alike
    from recon._arrays import LookupTable

    find = LookupTable(keys)
    assert np.array_equal(find(queries), want) and np.array_equal(find(table), want[:60_000].reshape(-1, 6))
    assert LookupTable(np.zeros(0, np.int64))([1]).tolist() == [-1]


def test_rows_in_box_is_numpys_all_within():
    from recon._arrays import rows_in_box

    rng = np.random.default_rng(6)
    p = rng.uniform(-2, 2, (20_000, 3))
    p[::97, 1] = np.nan
    p[5] = [1.0, -1.0, 0.5]  # on the box's faces: inside (closed box)
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.5, 0.5])
    want = np.all((p >= lo) & (p <= hi), axis=1)
    assert np.array_equal(rows_in_box(p, lo, hi), want) and want[5] and want.sum() > 1000
    assert rows_in_box(np.zeros((0, 3)), lo, hi).shape == (0,)


def test_nan_filled_is_numpys_full():
    from recon._arrays import nan_filled

    for shape in ((3, 5, 7), (1 << 10, 1 << 11), (0, 4)):
        a = nan_filled(shape)
        assert a.shape == shape and a.dtype == np.float32 and a.flags.c_contiguous and np.isnan(a).all()


def test_box_distances_are_numpys_norm_bit_for_bit():
    """The far-outlier distances (untiled and tiled) from the kernel: numpy's norm of the clipped
    offsets, bit for bit, at every magnitude, overflow to inf included."""
    from recon.io._clean_kernels import box_distances

    rng = np.random.default_rng(8)
    for scale in (1e-3, 1.0, 1e6, 1e300):
        p = rng.standard_normal((30_000, 3)) * scale
        p[::11] *= 40.0
        lo, hi = np.quantile(p, 0.02, axis=0), np.quantile(p, 0.98, axis=0)
        with np.errstate(over="ignore", invalid="ignore"):
            want = np.linalg.norm(np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0), axis=1)
        got = box_distances(p, lo, hi)
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64))
        assert (got == 0).sum() > 20_000
    assert np.isinf(got).any()  # 1e300 * 40 overflows, as numpy's does


@pytest.mark.parametrize("runs", [1, 2, 7, 50])
def test_merge_sorted_runs_is_the_lexsort_of_the_whole(runs):
    """The tiled propagation's join: runs each in (key, code, place) order, with many equal keys and
    codes (ties broken by the next column), empty runs among them, give the lexsort of the whole."""
    rng = np.random.default_rng(runs)
    n = 20_000
    key = rng.integers(0, 40, n).astype(np.uint32)
    code = rng.integers(0, 30, n).astype(np.uint64)
    place = rng.permutation(n).astype(np.int64) << 16
    cuts = np.sort(rng.integers(0, n + 1, runs - 1))
    starts = np.r_[0, cuts, n].astype(np.int64)
    if runs > 2:
        starts[2] = starts[1]  # an empty run
    for a, b in zip(starts[:-1], starts[1:]):
        o = np.lexsort((place[a:b], code[a:b], key[a:b])) + a
        key[a:b], code[a:b], place[a:b] = key[o], code[o], place[o]
    got = _arrays.merge_sorted_runs(key, code, place, starts)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, np.lexsort((place, code, key)))


def test_merge_sorted_runs_refuses_a_run_out_of_order():
    key = np.array([1, 0, 2], np.uint32)  # the first run (0:2) is not sorted
    code = np.zeros(3, np.uint64)
    place = np.arange(3, dtype=np.int64)
    with pytest.raises(ValueError, match="not in strictly increasing"):
        _arrays.merge_sorted_runs(key, code, place, np.array([0, 2, 3]))
    with pytest.raises(ValueError, match="runs"):
        _arrays.merge_sorted_runs(key, code, place, np.array([0, 2]))


@pytest.mark.parametrize("case", ["terrain", "volume", "sparse", "outside", "tiny"])
def test_nearest_distances_within_is_the_trees_bounded_query(case):
    """The binned search gives cKDTree's distances bit for bit where a point lies nearer than the
    reach, and inf where none does (a point exactly at the reach included, as the tree does), on a
    flat cloud, a volume, a cloud too sparse for cells (the tree itself), queries around and far
    outside the points, and a reach below every spacing."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(11)
    p = rng.random((20_000, 3))
    q = rng.random((6_000, 3)) * 1.4 - 0.2
    reach = 0.02
    if case == "terrain":
        p[:, 2] *= 0.01
    elif case == "sparse":
        p = np.array([[0.0, 0, 0], [1e6, 0, 0], [0, 0, 1e6]])
        q = np.array([[0.0, 0, 0.5], [1e6, 0.01, 0], [3.0, 3, 3]])
        reach = 1.0
    elif case == "outside":
        q = np.concatenate([q, [[5.0, 5, 5], [-3.0, 0.5, 0.5], [0.5, 0.5, 1.0 + reach]], p[:50] + [reach, 0, 0]])
    elif case == "tiny":
        reach = 1e-7
        q = np.concatenate([q, p[:20], p[20:30] + [1e-8, 0, 0]])
    want = cKDTree(p).query(q, distance_upper_bound=reach)[0]
    got = _arrays.nearest_distances_within(p, q, reach)
    np.testing.assert_array_equal(got, want)
    assert np.isfinite(want).any() and np.isinf(want).any()


def test_sort3_orders_every_permutation_with_ties():
    from itertools import permutations

    from recon._arrays import sort3

    for vals in ([1, 2, 3], [2, 2, 5], [7, 7, 7], [-1.5, 0.0, 2.25], [3.0, -0.0, 0.0]):
        for p in permutations(vals):
            got = sort3(*p)
            assert list(got) == sorted(vals), (p, got)


@pytest.mark.parametrize("case", ["volume", "plane", "fewer_than_k", "duplicates", "isolated", "outside"])
def test_kth_distances_are_the_trees(case):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(11)
    if case == "volume":
        pts = rng.random((20000, 3))
    elif case == "plane":  # a surface: the cells shrink until the occupied ones hold a few points
        pts = np.c_[rng.random((20000, 2)) * 100, rng.random(20000) * 0.1]
    elif case == "fewer_than_k":
        pts = rng.random((5, 3))
    elif case == "duplicates":
        pts = np.repeat(rng.random((50, 3)), 4, axis=0)
    elif case == "isolated":  # points far from every other: more rings than searched, the tree answers
        pts = np.r_[np.c_[rng.random((20000, 2)), np.zeros(20000)], [[50.0, 50.0, 0.0], [-40.0, 7.0, 3.0]]]
    else:
        pts = rng.random((3000, 3))
    queries = pts[::7] if case != "outside" else rng.random((500, 3)) * 4 - 1.5
    kd = _arrays.KthDistances(pts)
    for k in (1, 5, 17):
        got = kd(queries, k)
        want = cKDTree(pts).query(queries, k=k)[0]
        want = want if want.ndim == 1 else want[:, -1]
        assert np.array_equal(got, want), (case, k)
    if case == "isolated":
        assert kd(pts[-2:], 3)[0] > 40  # the isolated points went to the tree and got their distances


def test_unique_pairs_orders_the_distinct_rows():
    """``unique_pairs``: the distinct (a, b) rows in increasing (a, b) order, the first row of each and
    every row's number, as numpy's unique over the rows gives them (negative values too)."""
    from recon._arrays import unique_pairs

    rng = np.random.default_rng(5)
    a = rng.integers(-3, 40, 500)
    b = rng.integers(-1, 7, 500)
    first, inv = unique_pairs(a, b)
    rows, want_first, want_inv = np.unique(np.column_stack([a, b]), axis=0, return_index=True, return_inverse=True)
    assert np.array_equal(first, want_first) and np.array_equal(inv, want_inv.reshape(-1))
    assert np.array_equal(np.column_stack([a, b])[first], rows)
    assert [len(x) for x in unique_pairs(np.zeros(0, np.int64), np.zeros(0, np.int64))] == [0, 0]
