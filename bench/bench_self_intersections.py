"""Self-intersection detection and removal on a ~100k-triangle muscle, next to PyMeshLab and
Blender's BVHTree.  Run: python bench/bench_self_intersections.py [--quick]

The muscle is vastus_medialis_l (27k faces) after one Loop subdivision (109k faces).  A clean copy
measures detection cost; a copy with a fold (a band of vertices pushed through the opposite side)
measures removal.  Blender is timed with its tree build (FromPolygons needs Python lists).
BVHTree.overlap and Sinew's detection use every core (two threads), PyMeshLab one, so each
detection is also timed in a child process bound to one CPU (``one core``): the per-core cost,
which is what the batch run's one-object-per-worker parallelism sees. The detectors take turns
within each repeat (best of 5), so that all see the same load.
The split of the folded copy's intersecting faces is timed with core.cdt's triangulation and,
where the ``cgal`` package imports (not on Python 3.13), with CGAL's, which it replaced.
``--quick``: popliteus_l (3k faces) without subdivision, one repeat.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import best_of, cgal_triangulate, parse_args, print_table, ratio, read_real  # noqa: E402

from core.self_intersections import arrangement as si  # noqa: E402  (the split step, patched below)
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


def detection_times(v, vf, f, repeat, have_bpy):
    """Seconds (best of ``repeat``) and result of each detector on the clean and the folded copy.
    The detectors take turns within each repeat: on a shared machine whose load changes by the
    second, timing each one's repeats in a block compared them under different loads."""
    detectors = {"sinew": lambda x: find_self_intersections(x, f), "pymeshlab": lambda x: pymeshlab_detect(x, f)}
    if have_bpy:
        detectors["blender BVHTree"] = lambda x: bvh_detect(x, f)
    describe = {
        "sinew": lambda pairs: f"{len(pairs)} pairs, {len(np.unique(pairs))} faces",
        "pymeshlab": lambda n: f"{n} faces",
        "blender BVHTree": lambda n: f"{n} pairs",
    }
    rows = {}
    for label, verts in (("clean", v), ("folded", vf)):
        best, out = {}, {}
        for _ in range(repeat):
            for name, detect in detectors.items():
                t, out[name] = best_of(lambda: detect(verts))
                best[name] = min(best.get(name, t), t)
        for name in detectors:
            rows[f"detect {label}: {name}"] = (best[name], describe[name](out[name]))
    return rows


def split_times(v, f, repeat):
    """Seconds of the split step of removing the fold (the last ``_Arrangement`` the removal made,
    split again) with core.cdt and, if it imports, CGAL; interleaved, best of ``repeat``."""
    made = []
    init = si._Arrangement.__init__

    def keep(self, *args):
        init(self, *args)
        made.append(self)

    si._Arrangement.__init__ = keep
    try:
        remove_self_intersections(v, f)
    finally:
        si._Arrangement.__init__ = init
    try:
        import CGAL  # noqa: F401

        candidates = {"core.cdt": si.triangulate, "CGAL": cgal_triangulate}
    except ImportError:
        candidates = {"core.cdt": si.triangulate}
    own, best = si.triangulate, {}
    try:
        for _ in range(max(repeat, 5)):
            for label, fn in candidates.items():
                si.triangulate = fn
                t, out = best_of(made[-1].split)
                best[label] = min(best.get(label, t), t)
    finally:
        si.triangulate = own
    return best, len(out[3])


def one_core_times(args):
    """The same detections in a child process bound to one CPU before Blender starts its
    threads: BVHTree.overlap and Sinew's detection use every core they have, PyMeshLab one."""
    command = [sys.executable, __file__, "--one-core"] + (["--quick"] if args.quick else [])
    out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    args = parse_args(
        __doc__,
        lambda ap: ap.add_argument("--one-core", action="store_true", help="(internal) bind to one CPU, print JSON"),
    )
    if args.one_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    repeat = 1 if args.quick else 5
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
    detect = detection_times(v, vf, f, repeat, have_bpy)
    if args.one_core:
        print(json.dumps({k: t for k, (t, _) in detect.items()}))
        return
    single = one_core_times(args) if hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) > 1 else {}
    rows = [(k, t, single.get(k, "-"), result) for k, (t, result) in detect.items()]
    t_rm, (ov, of, res) = best_of(lambda: remove_self_intersections(vf, f))
    rows.append(
        (
            "remove folded: sinew",
            t_rm,
            "-",
            f"{res.pairs_before} -> {res.pairs_after} pairs, {res.faces_removed} faces removed, "
            f"{res.faces_split} split, volume {res.volume_before:.0f} -> {res.volume_after:.0f} mm3",
        )
    )

    splits, n_split = split_times(vf, f, repeat)
    rows += [(f"split folded: {label}", t, "-", f"{n_split} faces re-triangulated") for label, t in splits.items()]

    print_table(
        ["case", "all cores s", "one core s", "result"],
        rows,
        title=f"{name}{'' if args.quick else ', Loop-subdivided'}: {len(f)} faces, {len(v)} vertices",
    )
    ratios = []
    for cores, times in (("all cores", {k: t for k, (t, _) in detect.items()}), ("one core", single)):
        for label in ("clean", "folded"):
            ours = times.get(f"detect {label}: sinew")
            if ours is None:
                continue
            bvh = times.get(f"detect {label}: blender BVHTree")
            ratios.append(
                [
                    f"detect {label}, {cores}",
                    ratio(times[f"detect {label}: pymeshlab"], ours),
                    ratio(bvh, ours) if bvh else "-",
                ]
            )
    print_table(["", "pymeshlab/sinew", "blender/sinew"], ratios, title="ratios (> 1: Sinew faster; noisy machine)")
    if "CGAL" in splits:
        print(f"split folded, CGAL / core.cdt: {ratio(splits['CGAL'], splits['core.cdt'])}")
    topo = mesh.topology(of)
    print(f"removal output: closed {topo.closed}, oriented {topo.oriented}, components {topo.components}")


if __name__ == "__main__":
    main()
