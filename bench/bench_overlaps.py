"""Overlap stage vs bare manifold3d on the same subtractions (vhf_knee_l, 21 objects; --leg: the
whole left leg, 63 objects).

The bare run does only what any overlap removal must: build each solid, offset it, and subtract
the offsets of later objects whose boxes touch. Sinew's stage adds the per-pair before/after
intersection volumes, the unchanged-object detection and the piece split; the ratio is that cost.
A second bare run subtracts all of an object's later offsets in one ``batch_boolean`` (one
boolean per object instead of one per pair); both bare runs report CPU seconds too, since on two
cores manifold3d's own threads already use both.

    python bench/bench_overlaps.py [--quick] [--leg]

``--quick``: only the vastus intermedius / lateralis pair (the data's one real 6.6 mm^3 overlap).
The stage runs twice: in this process, and as the batch runs it, its objects' subtractions in two
worker processes (``run_each``); the bare loop uses manifold3d's own threads on both cores. In the
first run the sliver cleanup of each cut (``core.overlaps._clean_cut``, one thread of numpy) is
timed as well: the stage less that time is the rest of its work (the booleans, the per-pair
volumes, the pieces), to set against the bare loop, which does no cleanup.
"""

import sys
import threading
from functools import wraps
import time
from pathlib import Path

import manifold3d as m3
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SCENES, best_of, parse_args, print_table, ratio  # noqa: E402

from core.dataset import load_manifest  # noqa: E402
import core.overlaps  # noqa: E402
from core.overlaps import OFFSET_MM, job_groups, raw_offset, release_cache, remove_overlaps  # noqa: E402
from core.workers import Worker, call_in_subprocess, run_queued  # noqa: E402

KNEE = SCENES / "vhf_knee_l.json"
LEG = SCENES / "vhf_left_leg_l.json"
QUICK = ("vastus_intermedius_l", "vastus_lateralis_l")


def solid(v, f):
    return m3.Manifold(
        m3.Mesh64(vert_properties=np.ascontiguousarray(v, np.float64), tri_verts=np.ascontiguousarray(f, np.uint32))
    )


def bare(surfaces, order):
    solids = {n: solid(*surfaces[n]) for n in order}
    offsets = {n: solid(raw_offset(*surfaces[n], OFFSET_MM), surfaces[n][1]) for n in order}
    boxes = {n: np.array(offsets[n].bounding_box()).reshape(2, 3) for n in order}
    done = 0
    for i, a in enumerate(order):
        cut = solids[a]
        for b in order[i + 1 :]:
            box_a = np.array(cut.bounding_box()).reshape(2, 3)
            if np.all(box_a[0] <= boxes[b][1]) and np.all(boxes[b][0] <= box_a[1]):
                cut = cut - offsets[b]
                done += 1
        cut.to_mesh64()  # force the lazy booleans, as a caller needing arrays would
    return done


def bare_batched(surfaces, order):
    """The same subtractions, all of an object's in one ``batch_boolean`` (its original's box
    against the later offsets': the cut's box is known only after the boolean)."""
    solids = {n: solid(*surfaces[n]) for n in order}
    offsets = {n: solid(raw_offset(*surfaces[n], OFFSET_MM), surfaces[n][1]) for n in order}
    boxes = {n: np.array(offsets[n].bounding_box()).reshape(2, 3) for n in order}
    done = 0
    for i, a in enumerate(order):
        box_a = np.array(solids[a].bounding_box()).reshape(2, 3)
        near = [
            offsets[b] for b in order[i + 1 :] if np.all(box_a[0] <= boxes[b][1]) and np.all(boxes[b][0] <= box_a[1])
        ]
        done += len(near)
        cut = m3.Manifold.batch_boolean([solids[a], *near], m3.OpType.Subtract) if near else solids[a]
        cut.to_mesh64()
    return done


def timed(fn):
    """``(wall s, CPU s of this process, result)``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def in_workers(processes):
    """A ``run_each`` over worker processes, scheduled as the batch's stage does
    (``core.overlaps.job_groups``, ``core.workers.run_queued``)."""

    def run_each(function, jobs):
        def call(k, process):
            return call_in_subprocess(function, stage="overlaps", worker=process, job=jobs[k])

        done = run_queued(processes, job_groups(jobs, len(processes)), call, threading.Event())
        for process in processes:
            call_in_subprocess(release_cache, stage="overlaps", worker=process)
        return [done[k] for k in range(len(jobs))]

    return run_each


def timing_cleanup(seconds):
    """``core.overlaps._clean_cut`` as it is, its time added to ``seconds[0]``; returns the
    original, to put back."""
    original = core.overlaps._clean_cut

    @wraps(original)
    def timed_clean_cut(*args):
        start = time.perf_counter()
        try:
            return original(*args)
        finally:
            seconds[0] += time.perf_counter() - start

    core.overlaps._clean_cut = timed_clean_cut
    return original


def main():
    args = parse_args(
        __doc__, lambda ap: ap.add_argument("--leg", action="store_true", help="the whole left leg instead of the knee")
    )
    scene = LEG if args.leg else KNEE
    ds = load_manifest(scene)
    objects = [o for o in ds.objects if o.name in QUICK] if args.quick else ds.objects
    # the raw data's surfaces that manifold3d rejects would send Sinew to its region-growing
    # fallback and the bare loop nowhere: the pipeline repairs them first (stage 4), here they are
    # left out of both runs
    rejected = [o.name for o in objects if solid(o.vertices, o.faces).status() != m3.Error.NoError]
    objects = [o for o in objects if o.name not in rejected]
    if rejected:
        print(f"left out (manifold3d rejects them as they are in the data): {', '.join(rejected)}")
    surfaces = {o.name: (o.vertices, o.faces) for o in objects}
    roles = {o.name: o.role for o in objects}
    triangles = sum(len(f) for _, f in surfaces.values())

    cleanup = [0.0]
    original = timing_cleanup(cleanup)
    try:
        t_stage, cpu_stage, (_, res) = timed(lambda: remove_overlaps(surfaces, roles))
    finally:
        core.overlaps._clean_cut = original
    cuts = sum(o.status in ("cut", "pieces") for o in res.objects.values())
    processes = [Worker() for _ in range(2)]
    try:
        for process in processes:  # started before the clock: the batch's workers outlive a stage
            call_in_subprocess(release_cache, stage="overlaps", worker=process)
        t_workers, _ = best_of(lambda: remove_overlaps(surfaces, roles, run_each=in_workers(processes)))
    finally:
        for process in processes:
            process.close()
    t_bare, cpu_bare, done = timed(lambda: bare(surfaces, res.order))
    t_batched, cpu_batched, done_batched = timed(lambda: bare_batched(surfaces, res.order))

    print_table(
        ["run", "time s", "CPU s", "subtractions", "skipped (bbox)"],
        [
            ["sinew remove_overlaps", t_stage, cpu_stage, res.subtractions, res.pairs_skipped_bbox],
            [f"  of it: sliver cleanup of {cuts} cuts", cleanup[0], "", "", ""],
            ["  the rest: booleans, volumes, pieces", t_stage - cleanup[0], "", "", ""],
            ["sinew, 2 worker processes", t_workers, "", res.subtractions, res.pairs_skipped_bbox],
            ["bare manifold3d a - off(b)", t_bare, cpu_bare, done, ""],
            ["bare, one batch_boolean per object", t_batched, cpu_batched, done_batched, ""],
        ],
        title=f"{scene.stem}{' (--quick pair)' if args.quick else ''}: {len(surfaces)} objects, "
        f"{triangles} triangles, offset {OFFSET_MM} mm",
    )
    print(
        f"bare/sinew: {ratio(t_bare, t_stage)} in one process, {ratio(t_bare, t_workers)} in 2 workers (< 1 is "
        "Sinew's overhead: per-pair before/after volumes, change detection, pieces, sliver cleanup; noisy machine)"
    )
    print(
        f"bare/(sinew less its cleanup): {ratio(t_bare, t_stage - cleanup[0])} in one process (the cleanup is "
        f"{100 * cleanup[0] / t_stage:.0f} % of the stage; the bare loop leaves the slivers in)"
    )
    print(f"bare/batched: {ratio(t_bare, t_batched)} (< 1: one boolean per object is slower than one per pair)")
    top = sorted(res.pairs, key=lambda p: -p.removed_mm3)[:5]
    print_table(
        ["a", "b", "before mm3", "after mm3", "removed mm3"],
        [[p.a, p.b, p.volume_before_mm3, p.volume_after_mm3, p.removed_mm3] for p in top],
        title="largest subtractions",
    )


if __name__ == "__main__":
    main()
