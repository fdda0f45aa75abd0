"""How each stage's time and peak memory grow with the input: ~16k, 65k, 260k, 1M, 2M triangles.

    python bench/bench_scaling.py [--quick] [--levels 0 1 2 3 4] [--stages ...] [--repeat 1] [--timeout 900]

The input is the real peroneus_longus_l (16,216 triangles) with each triangle cut into n²
(``common.split``, n = 1, 2, 4, 8, 11 for levels 0-4): the same shape with 4x the triangles per
level up to 1M, then 1.96 M. Every (stage, size) runs in a fresh process; memory
is its peak RSS minus the baseline of an interpreter with the libraries loaded. The exponent k
of time ~ triangles^k is fitted on the log-log points (k ~ 1: linear).

- smooth: Taubin, N=200 iteration pairs (the time is proportional to N; the pipeline uses 1000);
- self-intersection detection: ``find_self_intersections`` on the (clean) surface;
- overlaps: ``remove_overlaps`` on two copies, the second shifted by a tenth of the length
  (32 mm, ~47k mm³ of overlap; a third cleared the curved muscle), so every size has the same
  overlap to subtract;
- tendon: ``generate_tendon`` down to a foot top 60 mm below the muscle (30 rows of 2 mm);
- hulls: the attachment hull of the lowest 10 % of the vertices, and its node set on the surface;
- tet meshing: CGAL with the muscle criteria of the paper's Table 1. The sizing is fixed in mm,
  so the tet count stays about the same and the growth is the cost of the finer input surface.
  The export writes those tets, so it does not grow with the input surface and is not here.

``--quick``: plantaris_l (1.9k triangles) at levels 0 and 1. ``--levels``: the sizes to run
(e.g. ``--levels 4`` alone, the others in another process side by side).
"""

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    baseline_rss_mb,
    describe_slope,
    import_libraries,
    log_log_slope,
    measure,  # noqa: E402
    parse_args,
    print_table,
    read_real,
    split,
)

SMOOTH_ITERATIONS = 200
#: each level's cut of every triangle into n² (16k to 1.96 M triangles on peroneus_longus_l)
SPLITS = (1, 2, 4, 8, 11)
STAGES = ("smooth", "self_intersections", "tendon", "overlaps", "hulls", "tetmesh")


def _mesh(name, level):
    v, f = read_real(name)
    return split(v, f, SPLITS[level])


def run_case(stage, name, level):
    """``stage`` on ``name`` at ``level`` (:data:`SPLITS`): (triangles, seconds of the stage, note)."""
    import_libraries()
    v, f = _mesh(name, level)
    t = time.perf_counter()
    if stage == "smooth":
        from core.smooth import taubin_smooth

        taubin_smooth(v, f, iterations=SMOOTH_ITERATIONS)
        note = ""
    elif stage == "self_intersections":
        from core.self_intersections import find_self_intersections

        note = f"{len(find_self_intersections(v, f))} pairs"
    elif stage == "overlaps":
        from core.overlaps import remove_overlaps

        extent = np.ptp(v, axis=0)
        shift = np.where(extent == extent.max(), extent / 10, 0.0)  # along the length
        _, r = remove_overlaps({"a": (v, f), "b": (v + shift, f)}, {"a": "muscle", "b": "muscle"})
        note = f"removed {sum(p.removed_mm3 for p in r.pairs):.0f} mm3"
    elif stage == "tendon":
        from core.tendons import generate_tendon

        _, new_f, r = generate_tendon(
            v, f, foot_top_height=float(v[:, 2].min()) - 60.0, superior=np.array([0.0, 0.0, 1.0])
        )
        note = f"{r.status}, {len(new_f) - len(f)} faces added"
    elif stage == "hulls":
        from core.hulls import node_sets, region_hull

        low = np.argsort(v[:, 2])[: max(4, len(v) // 10)]
        hull = region_hull(v, low)
        note = f"{len(node_sets(v, {'a': hull})['a'])} in set"
    else:
        from core.tetmesh import MUSCLE_SIZING, tetrahedralize

        _, tets, r = tetrahedralize(v, f, sizing=MUSCLE_SIZING, backend="cgal")
        note = f"{len(tets)} tets"
    return len(f), time.perf_counter() - t, note


def main():
    args = parse_args(
        __doc__,
        lambda ap: (
            ap.add_argument(
                "--levels", type=int, nargs="+", default=list(range(len(SPLITS))), choices=range(len(SPLITS))
            ),
            ap.add_argument("--timeout", type=float, default=900.0),
            ap.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES),
            ap.add_argument("--repeat", type=int, default=1, help="runs per case; the fastest counts"),
        ),
    )
    name, levels = ("plantaris_l", [0, 1]) if args.quick else ("peroneus_longus_l", args.levels)
    base = baseline_rss_mb()
    cuts = ", ".join(f"{SPLITS[i]}²" for i in levels)
    print(f"{name}, each triangle cut into {cuts}; baseline RSS {base:.0f} MB (subtracted); noisy shared machine")
    rows, summary = [], []
    for stage in args.stages:
        sizes, times, mems = [], [], []
        for level in levels:
            runs = [
                measure(run_case, stage=stage, name=name, level=level, timeout=args.timeout) for _ in range(args.repeat)
            ]
            m = min(runs, key=lambda r: math.inf if r.error else r.result[1])
            if m.error:
                rows.append([stage, "-", math.nan, math.nan, m.error[:70]])
                continue
            tris, seconds, note = m.result
            sizes.append(tris)
            times.append(seconds)
            mems.append(max(m.peak_rss_mb - base, 1.0))
            rows.append([stage, tris, seconds, m.peak_rss_mb - base, note])
        k_t, k_m = log_log_slope(sizes, times), log_log_slope(sizes, mems)
        k_last = log_log_slope(sizes[-2:], times[-2:])
        summary.append([stage, k_t, k_last, describe_slope(k_last), k_m, describe_slope(k_m)])
    print_table(["stage", "triangles", "time s", "RSS MB", "note"], rows)
    print_table(
        ["stage", "time k", "k last step", "time (last step)", "memory k", "memory"],
        summary,
        title="fitted exponents (value ~ triangles^k; the last step, between the two largest sizes, "
        "is the asymptotic one)",
    )


if __name__ == "__main__":
    main()
