"""Overlap stage vs bare manifold3d on the same subtractions (vhf_knee_l, 21 objects).

The bare run does only what any overlap removal must: build each solid, offset it, and subtract
the offsets of later objects whose boxes touch. Sinew's stage adds the per-pair before/after
intersection volumes, the unchanged-object detection and the piece split; the ratio is that cost.

    python bench/bench_overlaps.py
"""
import sys
import time
from pathlib import Path

import manifold3d as m3
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.dataset import load_manifest  # noqa: E402
from core.overlaps import OFFSET_MM, raw_offset, remove_overlaps  # noqa: E402

KNEE = ROOT.parent / "shared" / "data" / "scenes" / "vhf_knee_l.json"


def solid(v, f):
    return m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(v, np.float64),
                                 tri_verts=np.ascontiguousarray(f, np.uint32)))


def bare(surfaces, order):
    solids = {n: solid(*surfaces[n]) for n in order}
    offsets = {n: solid(raw_offset(*surfaces[n], OFFSET_MM), surfaces[n][1]) for n in order}
    boxes = {n: np.array(offsets[n].bounding_box()).reshape(2, 3) for n in order}
    done = 0
    for i, a in enumerate(order):
        cut = solids[a]
        for b in order[i + 1:]:
            box_a = np.array(cut.bounding_box()).reshape(2, 3)
            if np.all(box_a[0] <= boxes[b][1]) and np.all(boxes[b][0] <= box_a[1]):
                cut = cut - offsets[b]
                done += 1
        cut.to_mesh64()  # force the lazy booleans, as a caller needing arrays would
    return done


def main():
    ds = load_manifest(KNEE)
    surfaces = {o.name: (o.vertices, o.faces) for o in ds.objects}
    roles = {o.name: o.role for o in ds.objects}
    triangles = sum(len(f) for _, f in surfaces.values())

    t = time.perf_counter()
    _, res = remove_overlaps(surfaces, roles)
    t_stage = time.perf_counter() - t
    order = res.order

    t = time.perf_counter()
    done = bare(surfaces, order)
    t_bare = time.perf_counter() - t

    print(f"vhf_knee_l: {len(surfaces)} objects, {triangles} triangles, offset {OFFSET_MM} mm")
    print(f"{'run':<28}{'time_s':>8}{'subtractions':>14}{'skipped_bbox':>14}")
    print(f"{'sinew remove_overlaps':<28}{t_stage:>8.2f}{res.subtractions:>14}{res.pairs_skipped_bbox:>14}")
    print(f"{'bare manifold3d a - off(b)':<28}{t_bare:>8.2f}{done:>14}{'':>14}")
    print(f"overhead: x{t_stage / t_bare:.2f} (per-pair before/after volumes, change detection, pieces)")
    top = sorted(res.pairs, key=lambda p: -p.removed_mm3)[:5]
    print(f"\n{'a':<30}{'b':<30}{'before_mm3':>11}{'after_mm3':>10}{'removed_mm3':>12}")
    for p in top:
        print(f"{p.a:<30}{p.b:<30}{p.volume_before_mm3:>11.3f}{p.volume_after_mm3:>10.3f}{p.removed_mm3:>12.1f}")


if __name__ == "__main__":
    main()
