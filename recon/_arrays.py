"""numba kernels for the array chores numpy does slowly on (N, 3) rows: bounds, gathers, scatters,
unit rows, distances to a neighbour, the finite check, and the stable order of integer keys.

numpy's ``a[idx]`` and ``a.min(axis=0)`` on an (N, 3) float64 array run a generic strided loop
(0.4 s each at 4M points on this 2-core box); these are plain parallel loops (0.01-0.1 s) that
give the same arrays, bit for bit.  Every result is independent of the thread count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

@njit(cache=True)
def _bounds(a):
    """One pass (memory-bound: a serial loop is as fast as a parallel one, and compiles in a fraction)."""
    n, d = a.shape
    lo = np.full(d, np.inf)
    hi = np.full(d, -np.inf)
    nan = np.zeros(d, np.bool_)
    for i in range(n):
        for c in range(d):
            v = a[i, c]
            if v < lo[c]:
                lo[c] = v
            if v > hi[c]:
                hi[c] = v
            if v != v:
                nan[c] = True
    for c in range(d):
        if nan[c]:  # NaN wins, as in numpy
            lo[c] = np.nan
            hi[c] = np.nan
    return lo, hi


@njit(cache=True, inline="always")
def sort3(a, b, c):
    """Three values in increasing order (a sorting network of three compare-swaps)."""
    if a > b:
        a, b = b, a
    if b > c:
        b, c = c, b
    if a > b:
        a, b = b, a
    return a, b, c


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(points.min(axis=0), points.max(axis=0))`` of an (N, d) float64 array, N >= 1 (NaN in a
    column gives NaN there, as numpy does)."""
    return _bounds(np.ascontiguousarray(points, dtype=np.float64))


@njit(cache=True, parallel=True)
def _take_rows(a, idx, out):
    for i in prange(idx.shape[0]):
        r = idx[i]
        for c in range(a.shape[1]):
            out[i, c] = a[r, c]


@njit(cache=True, parallel=True)
def _put_rows(a, idx, out):
    for i in prange(idx.shape[0]):
        r = idx[i]
        for c in range(a.shape[1]):
            out[r, c] = a[i, c]


def _as_2d(a):
    return a.reshape(a.shape[0], int(np.prod(a.shape[1:], dtype=np.int64)))


def take_rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]`` for a C-contiguous (N,) or (N, d) array and integer indices in range, as a new
    C-contiguous array."""
    a2 = _as_2d(a)
    out = np.empty((len(idx), a2.shape[1]), a.dtype)
    _take_rows(a2, idx, out)
    return out.reshape((len(idx),) + a.shape[1:])


def put_rows(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The array ``out`` with ``out[order] = a``: rows worked on in ``order`` (a permutation) put
    back in their own places."""
    a2 = _as_2d(a)
    out = np.empty_like(a2)
    _put_rows(a2, order, out)
    return out.reshape(a.shape)


@njit(cache=True)
def _fix_runs(packed, keys, low_bits, order):
    """Unpack the sorted ``packed`` into ``order`` and sort its short runs of equal high bits by
    the low ``low_bits`` bits of their keys, stably (insertion sort); returns the long runs'
    ``(start, end)`` pairs, left to the caller."""
    n = packed.shape[0]
    mask = np.uint64((1 << 32) - 1)
    for i in range(n):
        order[i] = np.int64(packed[i] & mask)
    lmask = np.uint64((1 << low_bits) - 1)
    long_runs = []
    i = 0
    while i < n:
        j = i + 1
        hi = packed[i] >> np.uint64(32)
        while j < n and (packed[j] >> np.uint64(32)) == hi:
            j += 1
        if j - i > 32:  # points packed in one place: sorted by the caller
            long_runs.append((i, j))
        elif j - i > 1:  # insertion sort by the low bits; equal ones keep their (index) order
            for a in range(i + 1, j):
                v = order[a]
                kv = np.uint64(keys[v]) & lmask
                b = a - 1
                while b >= i and (np.uint64(keys[order[b]]) & lmask) > kv:
                    order[b + 1] = order[b]
                    b -= 1
                order[b + 1] = v
        i = j
    return long_runs


@njit(cache=True, parallel=True)
def _pack(keys, shift, out):
    for i in prange(keys.shape[0]):
        out[i] = ((np.uint64(keys[i]) >> np.uint64(shift)) << np.uint64(32)) | np.uint64(i)


def argsort_stable(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` of integer keys, int64 (negative keys, or 2**32 of them
    and more: numpy's own).

    The keys' high 32 bits and each index are packed into one uint64 and sorted by numpy's
    (SIMD) sort, 5-10x faster than its stable argsort; the rare runs of equal high bits are then
    put in the order of their low bits.  Falls back to numpy past 2**32 keys.
    """
    keys = np.ascontiguousarray(keys)
    n = len(keys)
    if n >= 1 << 32 or n < 2 or keys.dtype.kind not in "iu" or (keys.dtype.kind == "i" and keys.min() < 0):
        return np.argsort(keys, kind="stable").astype(np.int64, copy=False)
    top = int(keys.max())
    low_bits = max(0, top.bit_length() - 32)
    packed = np.empty(n, np.uint64)
    _pack(keys, low_bits, packed)
    packed.sort()
    order = np.empty(n, np.int64)
    for i, j in _fix_runs(packed, keys, low_bits, order):
        run = order[i:j]
        low = keys[run].astype(np.uint64) & np.uint64((1 << low_bits) - 1)
        order[i:j] = run[np.argsort(low, kind="stable")]
    return order


@njit(cache=True)
def _nonfinite_rows(a):
    count = 0
    first = -1
    for i in range(a.shape[0]):
        for c in range(a.shape[1]):
            if not np.isfinite(a[i, c]):
                if first < 0:
                    first = i
                count += 1
                break
    return count, first


def nonfinite_rows(a: np.ndarray) -> tuple[int, int]:
    """``(rows holding a NaN or infinity, the first such row or -1)`` of a float (N, d) array."""
    if len(a) == 0:
        return 0, -1
    a2 = _as_2d(np.ascontiguousarray(a))
    count, first = _nonfinite_rows(a2)
    return int(count), int(first)


@njit(cache=True, parallel=True)
def _unit_rows(a, out, length):
    for i in prange(a.shape[0]):
        x = a[i, 0]
        y = a[i, 1]
        z = a[i, 2]
        ln = np.sqrt(x * x + y * y + z * z)
        length[i] = ln
        out[i, 0] = x / ln
        out[i, 1] = y / ln
        out[i, 2] = z / ln


def unit_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a / |a|, |a|)`` per row of a float64 (N, 3) array, as ``np.linalg.norm(a, axis=1)`` and the
    division give them (zero rows give NaN, as there); a new C-contiguous array."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    out = np.empty_like(a)
    length = np.empty(len(a))
    _unit_rows(a, out, length)
    return out, length


@njit(cache=True, parallel=True)
def _fill(a, value):
    step = 1 << 20
    for b in prange((a.shape[0] + step - 1) // step):
        for i in range(b * step, min(a.shape[0], (b + 1) * step)):
            a[i] = value


def nan_filled(shape) -> np.ndarray:
    """``np.full(shape, np.nan, np.float32)``, written by all threads: a grid's first touch of its
    pages (0.07-0.7 s at 512^3 from one thread, as the kernel has huge pages to give) is shared."""
    out = np.empty(shape, dtype=np.float32)
    _fill(out.reshape(-1), np.float32(np.nan))
    return out


@njit(cache=True, parallel=True)
def _column_distances(points, nbr, col, out):
    for i in prange(points.shape[0]):
        j = nbr[i, col]
        dx = points[j, 0] - points[i, 0]
        dy = points[j, 1] - points[i, 1]
        dz = points[j, 2] - points[i, 2]
        out[i] = np.sqrt(dx * dx + dy * dy + dz * dz)


def neighbour_distances(points: np.ndarray, neighbors: np.ndarray, col: int) -> np.ndarray:
    """``np.linalg.norm(points[neighbors[:, col]] - points, axis=1)``, bit for bit (differences,
    squares summed in x, y, z order, square root), without the (N, 3) temporaries."""
    out = np.empty(len(points))
    _column_distances(np.ascontiguousarray(points, dtype=np.float64), neighbors, int(col), out)
    return out


@njit(cache=True)
def _hash_slot(k, shift):
    # Fibonacci hashing: the high bits of the key times 2**64 / phi (uint64 arithmetic wraps)
    return np.int64((np.uint64(k) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))


@njit(cache=True)
def _build_table(keys, bits):
    size = 1 << bits
    shift = 64 - bits
    tkey = np.full(size, -1, np.int64)
    tval = np.empty(size, np.int64)
    for i in range(len(keys)):
        s = _hash_slot(keys[i], shift)
        while tkey[s] != -1:
            s = (s + 1) & (size - 1)
        tkey[s] = keys[i]
        tval[s] = i
    return tkey, tval


@njit(cache=True, parallel=True)
def _probe(tkey, tval, bits, queries, out):
    size = tkey.shape[0]
    shift = 64 - bits
    q = queries.ravel()
    o = out.ravel()
    for i in prange(q.shape[0]):
        k = q[i]
        r = -1
        if k >= 0:
            s = _hash_slot(k, shift)
            while tkey[s] != -1:
                if tkey[s] == k:
                    r = tval[s]
                    break
                s = (s + 1) & (size - 1)
        o[i] = r


class LookupTable:
    """The hash table of :func:`lookup`'s ``keys``, built once for several sets of queries:
    ``LookupTable(keys)(queries)`` is ``lookup(keys, queries)``."""

    def __init__(self, keys: np.ndarray):
        k = np.ascontiguousarray(keys, dtype=np.int64)
        self.n_keys = len(k)
        if self.n_keys and k.min() < 0:
            raise ValueError("lookup: keys must be non-negative")
        self.bits = max(4, int(2 * len(k) - 1).bit_length())  # a table at least twice the keys: short probes
        self.tkey, self.tval = _build_table(k, self.bits) if self.n_keys else (None, None)

    def __call__(self, queries: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(queries, dtype=np.int64)
        out = np.empty(q.shape, np.int64)
        if q.size == 0:
            return out
        if self.n_keys == 0:
            out[...] = -1
            return out
        _probe(self.tkey, self.tval, self.bits, q, out)
        return out


def lookup(keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Position in ``keys`` (distinct non-negative integers) of each of ``queries`` (any shape), -1
    where absent: ``np.searchsorted`` on sorted keys plus the equality check, or ``np.isin``'s
    positions, by a hash table (one cache miss a query, not a binary search's twenty)."""
    if np.size(queries) == 0:
        return np.empty(np.shape(queries), np.int64)
    return LookupTable(keys)(queries)



def unique_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows ``(a, b)`` of two integer arrays, in increasing ``(a, b)`` order: ``(first,
    inverse)``, the row where each first occurs and each row's number among them.  One int64 key a
    row (``a * M + b``, ``M`` past ``b``'s largest) where it fits, else a lexsort of the two."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    if len(a) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo_b = int(b.min())
    m = int(b.max()) - lo_b + 1
    lo_a = int(a.min())
    if int(a.max()) - lo_a < (2**62) // m:
        _, first, inv = np.unique((a - lo_a) * np.int64(m) + (b - lo_b), return_index=True, return_inverse=True)
        return first.astype(np.int64), inv.reshape(-1).astype(np.int64)
    order = np.lexsort((b, a))  # pragma: no cover - keys past 2**62
    sa, sb = a[order], b[order]
    new = np.r_[True, (sa[1:] != sa[:-1]) | (sb[1:] != sb[:-1])]
    inv = np.empty(len(a), np.int64)
    inv[order] = np.cumsum(new) - 1
    return order[new], inv

@njit(cache=True, parallel=True)
def _in_box(points, lo, hi, out):
    for i in prange(points.shape[0]):
        ok = True
        for c in range(3):
            v = points[i, c]
            if not (v >= lo[c] and v <= hi[c]):
                ok = False
        out[i] = ok


def rows_in_box(points: np.ndarray, lo, hi) -> np.ndarray:
    """``np.all((points >= lo) & (points <= hi), axis=1)`` of (N, 3) float64 rows (NaN: outside)."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    out = np.empty(len(p), np.bool_)
    if len(p):
        _in_box(p, np.ascontiguousarray(np.broadcast_to(lo, 3), dtype=np.float64),
                np.ascontiguousarray(np.broadcast_to(hi, 3), dtype=np.float64), out)
    return out


@njit(cache=True, inline="always")
def _before(key, code, place, i, j):
    """Whether entry ``i`` sorts before entry ``j`` by ``(key, code, place)``."""
    if key[i] != key[j]:
        return key[i] < key[j]
    if code[i] != code[j]:
        return code[i] < code[j]
    return place[i] < place[j]


@njit(cache=True)
def _merge_runs(key, code, place, starts, out):
    """k-way merge by a binary heap of the runs' heads; returns whether the result is in strictly
    increasing order (False when a run was not sorted, or two entries are equal)."""
    k = starts.shape[0] - 1
    heap = np.empty(k, np.int64)
    pos = starts[:-1].copy()
    n = 0
    for r in range(k):
        if pos[r] < starts[r + 1]:
            c = n  # sift up
            heap[c] = r
            n += 1
            while c > 0:
                p = (c - 1) // 2
                if _before(key, code, place, pos[heap[c]], pos[heap[p]]):
                    heap[c], heap[p] = heap[p], heap[c]
                    c = p
                else:
                    break
    ok = True
    for t in range(out.shape[0]):
        r = heap[0]
        i = pos[r]
        out[t] = i
        if t > 0 and not _before(key, code, place, out[t - 1], i):
            ok = False
        pos[r] += 1
        if pos[r] == starts[r + 1]:
            n -= 1
            heap[0] = heap[n]
        c = 0  # sift down
        while True:
            a = 2 * c + 1
            if a >= n:
                break
            if a + 1 < n and _before(key, code, place, pos[heap[a + 1]], pos[heap[a]]):
                a += 1
            if _before(key, code, place, pos[heap[a]], pos[heap[c]]):
                heap[c], heap[a] = heap[a], heap[c]
                c = a
            else:
                break
    return ok


def merge_sorted_runs(key: np.ndarray, code: np.ndarray, place: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``np.lexsort((place, code, key))`` of entries that come as runs each already in that order
    (run ``r`` is ``starts[r]:starts[r + 1]``) and are all distinct: their k-way merge, int64,
    O(n log k) instead of three sorts of the whole (the tiled propagation joins its tiles' sorted
    forest candidates by it: 55M of them at 50M points).

    Raises ``ValueError`` when a run is out of order or two entries are equal (the merge would not
    be the lexsort)."""
    key, code, place = (np.ascontiguousarray(a) for a in (key, code, place))
    starts = np.ascontiguousarray(starts, dtype=np.int64)
    n = len(key)
    if not (len(code) == len(place) == n and len(starts) >= 1 and starts[0] == 0 and starts[-1] == n
            and np.all(np.diff(starts) >= 0)):
        raise ValueError(f"merge_sorted_runs: {n} entries, runs {starts[:3].tolist()}..{starts[-1:].tolist()}")
    out = np.empty(n, np.int64)
    if not _merge_runs(key, code, place, starts, out):
        raise ValueError("merge_sorted_runs: a run is not in strictly increasing (key, code, place) order")
    return out


@njit(cache=True)
def _bin_points(points, lo, cell, dims):
    """Counting sort of the points by their cell of side ``cell`` from ``lo`` (cells ``dims``):
    ``(starts (nx*ny*nz + 1,), order (N,))``, each cell's points in index order."""
    n = points.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    cid = np.empty(n, np.int64)
    counts = np.zeros(nx * ny * nz + 1, np.int64)
    for i in range(n):
        cx = min(max(int(math.floor((points[i, 0] - lo[0]) / cell)), 0), nx - 1)
        cy = min(max(int(math.floor((points[i, 1] - lo[1]) / cell)), 0), ny - 1)
        cz = min(max(int(math.floor((points[i, 2] - lo[2]) / cell)), 0), nz - 1)
        c = (cx * ny + cy) * nz + cz
        cid[i] = c
        counts[c + 1] += 1
    for c in range(nx * ny * nz):
        counts[c + 1] += counts[c]
    fill = counts[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cid[i]]] = i
        fill[cid[i]] += 1
    return counts, order


#: at most this many cells a point (or 2**20 cells) for the binned search; sparser: a tree
NEAREST_CELLS_PER_POINT = 8


def nearest_distances_within(points: np.ndarray, queries: np.ndarray, reach: float) -> np.ndarray:
    """Each query's distance to its nearest point where one lies nearer than ``reach``, inf
    elsewhere: ``cKDTree(points).query(queries, distance_upper_bound=reach)[0]`` with the same bits
    (the same sum of squares, then the square root), from a grid of cells (a quarter of the reach
    where that grid is dense enough, searched ring by ring around each query) instead of a tree.
    Falls back to the tree when even cells of the reach's side would be sparse."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    qv = np.ascontiguousarray(queries, dtype=np.float64)
    out = np.full(len(qv), np.inf)
    if len(p) == 0 or len(qv) == 0:
        return out
    reach = float(reach)
    lo, hi = bounds(p)
    grid = None
    if reach > 0 and np.isfinite(reach) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
        for per in (4, 2, 1):
            cell = reach / per
            d = np.floor((hi - lo) / cell) + 1
            if float(np.prod(d)) <= max(NEAREST_CELLS_PER_POINT * len(p), 2**20):
                grid = cell, d.astype(np.int64)  # the reach: ``per`` cells, ``per + 1`` rings
                break
    if grid is None:
        from scipy.spatial import cKDTree  # here only: a sparse cloud for its reach

        return cKDTree(p).query(qv, distance_upper_bound=reach, workers=-1)[0]
    cell, dims = grid
    starts, order = _bin_points(p, lo, cell, dims)
    d2 = np.empty(len(qv))
    _ring_search(p, order, starts, lo, cell, dims, qv, 1, int(max(dims)), reach, d2)  # settled by the reach
    near = d2 < reach * reach
    out[near] = np.sqrt(d2[near])
    return out


@njit(cache=True, parallel=True)
def _ring_search(points, order, starts, lo, cell, dims, queries, k, max_rings, reach, out):
    """Each query's k-th smallest squared distance to the binned points (itself included where it
    is one), ring by ring around its cell (clamped to the grid): after ring ``r`` every point nearer
    than ``r * cell`` (less the query's distance outside the grid) has been seen, so a query stops
    once its k-th is that near, or once the rings cover ``reach`` (nothing nearer is then unseen:
    inf where fewer than k were found), or past the grid's last ring.  Not settled within
    ``max_rings`` rings (an isolated point: the rings' cost grows with the fourth power of their
    number): -1, for the caller to ask a tree."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    last = max(nx, ny, nz)
    n_q = queries.shape[0]
    for blk in prange((n_q + 1023) // 1024):  # blocks of queries: one scratch array a block
        best = np.empty(k)  # the k smallest squared distances, increasing
        for q in range(blk * 1024, min(n_q, blk * 1024 + 1024)):
            x = queries[q, 0]
            y = queries[q, 1]
            z = queries[q, 2]
            best[:] = np.inf
            worst = np.inf  # best[k - 1], kept in a register
            found = 0
            ox = max(lo[0] - x, 0.0, x - (lo[0] + nx * cell))
            oy = max(lo[1] - y, 0.0, y - (lo[1] + ny * cell))
            oz = max(lo[2] - z, 0.0, z - (lo[2] + nz * cell))
            outside = math.sqrt(ox * ox + oy * oy + oz * oz)
            if outside >= reach:  # no point within the reach
                out[q] = np.inf
                continue
            cx = min(max(int(math.floor((x - lo[0]) / cell)), 0), nx - 1)
            cy = min(max(int(math.floor((y - lo[1]) / cell)), 0), ny - 1)
            cz = min(max(int(math.floor((z - lo[2]) / cell)), 0), nz - 1)
            settled = False
            for r in range(min(last, max_rings) + 1):
                for i in range(max(cx - r, 0), min(cx + r, nx - 1) + 1):
                    edge_i = i == cx - r or i == cx + r
                    for j in range(max(cy - r, 0), min(cy + r, ny - 1) + 1):
                        edge_j = edge_i or j == cy - r or j == cy + r
                        for kk in range(max(cz - r, 0), min(cz + r, nz - 1) + 1):
                            if not (edge_j or kk == cz - r or kk == cz + r):
                                continue  # inside the shell: seen in an earlier ring
                            c = (i * ny + j) * nz + kk
                            for t in range(starts[c], starts[c + 1]):
                                s = order[t]
                                dx = x - points[s, 0]
                                dy = y - points[s, 1]
                                dz = z - points[s, 2]
                                d2 = dx * dx + dy * dy + dz * dz  # the sum scipy's cKDTree takes
                                if d2 >= worst:
                                    continue
                                u = k - 1
                                while u > 0 and best[u - 1] > d2:
                                    best[u] = best[u - 1]
                                    u -= 1
                                best[u] = d2
                                worst = best[k - 1]
                                found += 1
                proven = (r - 1e-6) * cell - outside  # a hair short of r cells: the cells' rounding
                if proven > 0.0 and (proven >= reach or (found >= k and worst <= proven * proven)):
                    settled = True
                    break
                if r == last:  # every cell seen
                    settled = True
                    break
            out[q] = worst if settled else -1.0


class KthDistances:
    """``KthDistances(points)(queries, k)``: each query's distance to its k-th nearest point
    (itself among them where it is one of the points), as ``cKDTree(points).query(queries,
    k=k)[0][:, -1]`` gives it (the same sum of squares; inf where there are fewer than k points),
    from the points binned once in cells instead of a tree.  The cells are made smaller until the
    occupied ones hold a few points each (a surface fills few of its box's cells)."""

    def __init__(self, points: np.ndarray, per_cell: int = 8):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(self.points)
        self.lo, hi = bounds(self.points) if n else (np.zeros(3), np.zeros(3))
        ext = float(np.max(hi - self.lo)) if n else 0.0
        if n == 0 or not np.isfinite(ext):
            raise ValueError("KthDistances: no points, or coordinates that are not finite")
        if ext == 0.0:
            ext = 1.0
        cell = ext / max(1.0, round(float(n) ** (1.0 / 3.0)))  # ~one point a cell if they filled the box
        while True:
            dims = (np.floor((hi - self.lo) / cell) + 1).astype(np.int64)
            starts, order = _bin_points(self.points, self.lo, cell, dims)
            held = n / int(np.count_nonzero(np.diff(starts)))  # points an occupied cell
            if held <= per_cell or float(np.prod(dims)) * 8 > max(8 * n, 2**20):
                break
            # a surface's occupied cells hold points in proportion to the cell's area: jump there
            cell *= min(0.5, math.sqrt(per_cell / held))
        self.cell, self.dims, self.starts, self.order = cell, dims, starts, order

    #: rings searched around a query's cell before a tree is asked (isolated points)
    MAX_RINGS = 6

    def __call__(self, queries: np.ndarray, k: int) -> np.ndarray:
        qv = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        out = np.empty(len(qv))
        if len(qv):
            _ring_search(self.points, self.order, self.starts, self.lo, self.cell, self.dims, qv, int(k),
                         self.MAX_RINGS, np.inf, out)
            far = np.flatnonzero(out < 0)
            found = out > 0  # squared distances (0 stays 0)
            out[found] = np.sqrt(out[found])
            if len(far):
                from scipy.spatial import cKDTree  # here only: queries far from the points' cells

                d = cKDTree(self.points).query(qv[far], k=int(k))[0]
                out[far] = d if d.ndim == 1 else d[:, -1]
        return out
