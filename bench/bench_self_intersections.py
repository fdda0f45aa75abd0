"""Self-intersection detection and removal on a ~100k-triangle muscle, next to PyMeshLab and
Blender's BVHTree.  Run: python bench/bench_self_intersections.py [--quick]

The muscle is vastus_medialis_l (27k faces) after one Loop subdivision (109k faces).  A clean copy
measures detection cost; a copy with a fold (a band of vertices pushed through the opposite side)
measures removal.  Blender is timed with its tree build (FromPolygons needs Python lists).
``--quick``: popliteus_l (3k faces) without subdivision, one repeat.
"""
import sys
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import best_of, parse_args, print_table, ratio, read_real  # noqa: E402

from core import mesh  # noqa: E402
from core.self_intersections import find_self_intersections, remove_self_intersections  # noqa: E402


def pymeshlab_detect(v, f):
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return ms.current_mesh().selected_face_number()


def bvh_detect(v, f):
    from mathutils.bvhtree import BVHTree
    tree = BVHTree.FromPolygons(v.tolist(), f.tolist(), all_triangles=True)
    return len({tuple(sorted(p)) for p in tree.overlap(tree)})


def folded(v, f):
    """Push a band of the muscle's front through its back: an inverted fold."""
    v = v.copy()
    centre = v.mean(axis=0)
    axis = np.linalg.svd(v - centre, full_matrices=False)[2]
    t = (v - centre) @ axis[0]
    band = np.abs(t) < 0.08 * np.ptp(t)
    across = (v - centre) @ axis[2]
    front = band & (across > 0)
    v[front] -= np.outer(1.6 * across[front], axis[2])
    return v


def main():
    args = parse_args(__doc__)
    repeat = 1 if args.quick else 3
    name = "popliteus_l" if args.quick else "vastus_medialis_l"
    v, f = read_real(name)
    if not args.quick:
        v, f = trimesh.remesh.subdivide_loop(v, f)
    v, f = np.ascontiguousarray(v), np.ascontiguousarray(f, dtype=np.int64)
    vf = folded(v, f)
    try:
        import bpy  # noqa: F401  (mathutils comes with bpy)
        have_bpy = True
    except ImportError:
        have_bpy = False

    rows = []
    for label, verts in (("clean", v), ("folded", vf)):
        t_ours, pairs = best_of(lambda: find_self_intersections(verts, f), repeat)
        t_pml, n_pml = best_of(lambda: pymeshlab_detect(verts, f), repeat)
        rows.append((f"detect {label}: sinew", t_ours, f"{len(pairs)} pairs, {len(np.unique(pairs))} faces"))
        rows.append((f"detect {label}: pymeshlab", t_pml, f"{n_pml} faces"))
        if have_bpy:
            t_bvh, n_bvh = best_of(lambda: bvh_detect(verts, f), repeat)
            rows.append((f"detect {label}: blender BVHTree", t_bvh, f"{n_bvh} pairs"))
    t_rm, (ov, of, res) = best_of(lambda: remove_self_intersections(vf, f))
    rows.append(("remove folded: sinew", t_rm,
                 f"{res.pairs_before} -> {res.pairs_after} pairs, {res.faces_removed} faces removed, "
                 f"{res.faces_split} split, volume {res.volume_before:.0f} -> {res.volume_after:.0f} mm3"))

    print_table(["case", "time s", "result"], rows,
                title=f"{name}{'' if args.quick else ', Loop-subdivided'}: {len(f)} faces, {len(v)} vertices")
    by = {name: t for name, t, _ in rows}
    ratios = []
    for label in ("clean", "folded"):
        ours = by[f"detect {label}: sinew"]
        ratios.append([f"detect {label}", ratio(by[f"detect {label}: pymeshlab"], ours),
                       ratio(by[f"detect {label}: blender BVHTree"], ours) if have_bpy else "-"])
    print_table(["", "pymeshlab/sinew", "blender/sinew"], ratios, title="ratios (> 1: Sinew faster; noisy machine)")
    topo = mesh.topology(of)
    print(f"removal output: closed {topo.closed}, oriented {topo.oriented}, components {topo.components}")


if __name__ == "__main__":
    main()
