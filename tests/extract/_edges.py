"""An independent, slow check of a triangle mesh's connectivity, by directed edges.

Kept beside ``recon.mesh.topology.analyze_mesh`` as a cross-check: it shares no
code with it.
"""

from __future__ import annotations

from collections import Counter, defaultdict


def edge_check(faces, n_vertices: int) -> dict:
    """Counts of a face array's defects.

    Returns ``boundary_edges`` (undirected edges used once), ``nonmanifold_edges``
    (used more than twice), ``misoriented_edges`` (a directed edge used more
    than once), ``nonmanifold_vertices`` (faces around the vertex form more than
    one fan), ``unreferenced_vertices``, ``closed_oriented`` (every undirected
    edge used exactly once in each direction) and ``euler`` (V - E + F over the
    referenced vertices).
    """
    faces = [tuple(int(x) for x in f) for f in faces]
    directed = Counter()
    for a, b, c in faces:
        directed.update(((a, b), (b, c), (c, a)))
    undirected = Counter()
    for (u, v), n in directed.items():
        undirected[frozenset((u, v))] += n
    link = defaultdict(list)  # vertex -> edges opposite it
    for a, b, c in faces:
        link[a].append((b, c))
        link[b].append((c, a))
        link[c].append((a, b))
    nonmanifold_vertices = 0
    for v, edges in link.items():
        parent = {}

        def find(x):
            while parent.setdefault(x, x) != x:
                x = parent[x]
            return x

        for p, q in edges:
            parent[find(p)] = find(q)
        if len({find(p) for p, _ in edges}) != 1:
            nonmanifold_vertices += 1
    closed_oriented = all(n == 1 and directed.get((v, u), 0) == 1 for (u, v), n in directed.items())
    return {
        "boundary_edges": sum(1 for n in undirected.values() if n == 1),
        "nonmanifold_edges": sum(1 for n in undirected.values() if n > 2),
        "misoriented_edges": sum(1 for n in directed.values() if n > 1),
        "nonmanifold_vertices": nonmanifold_vertices,
        "unreferenced_vertices": n_vertices - len(link),
        "closed_oriented": bool(faces) and closed_oriented,
        "euler": len(link) - len(undirected) + len(faces),
    }
