"""Topology repair (core/repair.py) vs PyMeshLab's non-manifold repair + hole closing, same inputs.

    python bench/bench_repair.py [--quick]

Input: soleus_l subdivided to ~114k triangles with 100 non-manifold edges (a small closed
tetrahedron glued onto a surface edge: two sheets touching along it, as real segmentations
have) and 10 holes (the 2-rings of 10 vertices removed). Sinew: :func:`core.repair.repair_surface`
(split into sheets, cap, orient, drop the glued specks). Peer: PyMeshLab's
``meshing_repair_non_manifold_edges`` then ``meshing_close_holes``. Both are checked for what is
left (boundary and non-manifold edges). ``--quick``: popliteus_l, 10 edges, 2 holes.
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import best_of, parse_args, print_table, ratio, read_real, subdivided  # noqa: E402

from core import mesh  # noqa: E402
from core.repair import repair_surface  # noqa: E402


def defective(v, f, n_touching, n_holes, seed=13):
    """``(v, f)`` with ``n_touching`` glued tetrahedra (one non-manifold edge each) and ``n_holes``
    holes, on well separated parts of the surface."""
    rng = np.random.default_rng(seed)
    vn = mesh.vertex_normals(v, f)
    edges, _ = mesh.unique_edges(f)
    length = float(np.median(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)))
    # spread the defects: one per cell of a coarse grid over the surface
    cell = np.floor((v - v.min(axis=0)) / (8 * length)).astype(np.int64)
    _, first = np.unique(cell, axis=0, return_index=True)
    spots = rng.permutation(first)
    hole_centres, edge_starts = spots[:n_holes], spots[n_holes:]
    adjacency = mesh.vertex_adjacency_matrix(f, len(v))
    ring = np.zeros(len(v), dtype=bool)
    ring[hole_centres] = True
    for _ in range(2):
        ring |= (adjacency @ ring.astype(np.float64)) > 0
    drop = ring[f].all(axis=1)
    f = f[~drop]
    # an edge of a surviving face at each remaining spot, away from the holes
    near_hole = ring.copy()
    for _ in range(3):
        near_hole |= (adjacency @ near_hole.astype(np.float64)) > 0
    first_vertex, face = np.unique(f[:, 0], return_index=True)
    at = np.full(len(v), -1, dtype=np.int64)
    at[first_vertex] = face
    starts = edge_starts[(at[edge_starts] >= 0) & ~near_hole[edge_starts]][:n_touching]
    a, b = f[at[starts], 0], f[at[starts], 1]
    mid = 0.5 * (v[a] + v[b])
    out = 0.5 * (vn[a] + vn[b])
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    side = np.cross(v[b] - v[a], out)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    p = mid + length * (out + 0.5 * side)
    q = mid + length * (out - 0.5 * side)
    ip = len(v) + np.arange(len(a))
    iq = ip + len(a)
    v = np.vstack([v, p, q])
    # the tetrahedron (a, b, p, q) outside the surface, its faces oriented outward: it runs the
    # edge b -> a where the surface's face runs a -> b
    tets = [np.stack(t, axis=1) for t in ((b, a, ip), (a, b, iq), (a, iq, ip), (b, ip, iq))]
    f = np.vstack([f] + tets)
    return v, f


def sinew_repair(v, f):
    out_v, out_f, res, _ = repair_surface(v, f)
    return out_v, out_f, res


def pymeshlab_repair(v, f):
    import pymeshlab  # imported by main() before timing

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f))
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_close_holes(maxholesize=1000)
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix()


def left(f):
    t = mesh.topology(np.asarray(f, np.int64))
    return f"{t.boundary_edges} open, {t.nonmanifold_edges} non-manifold"


def main():
    args = parse_args(__doc__)
    import pymeshlab  # noqa: F401  (its import is not part of the time)

    if args.quick:
        name, (v, f), n_touching, n_holes, repeat = "popliteus_l", read_real("popliteus_l"), 10, 2, 1
    else:
        name, repeat = "soleus_l x4", 3
        v, f = subdivided(*read_real("soleus_l"), times=1)
        n_touching, n_holes = 100, 10
    dv, df = defective(v, f, n_touching, n_holes)
    topo = mesh.topology(df)
    t_sinew, (sv, sf, res) = best_of(lambda: sinew_repair(dv, df), repeat)
    t_pml, (pv, pf) = best_of(lambda: pymeshlab_repair(dv, df), repeat)
    print_table(
        ["input", "triangles", "non-manifold edges", "boundary edges"],
        [[name, len(df), topo.nonmanifold_edges, topo.boundary_edges]],
        title="Defective input",
    )
    print_table(
        ["tool", "seconds", "left", "holes closed", "volume mm3", "pymeshlab/sinew"],
        [
            [
                "sinew repair_surface",
                t_sinew,
                left(sf),
                res.holes_closed,
                mesh.signed_volume(sv, sf),
                ratio(t_pml, t_sinew),
            ],
            ["pymeshlab nm-edges + close_holes", t_pml, left(pf), "-", mesh.signed_volume(pv, pf), "1.00"],
        ],
        title="Repair (ratio > 1: Sinew faster; shared machine, noisy)",
    )
    print("\n" + "\n".join(res.report_lines()))


if __name__ == "__main__":
    main()
