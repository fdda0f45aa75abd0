"""Taubin N=1000 (λ=0.33, μ=-0.331): Sinew vs trimesh vs PyMeshLab on the same meshes, same run.

    python bench/bench_smooth.py [--quick] [--estimate [--repeat 3]]

trimesh's ``filter_taubin`` counts single steps (λ, μ alternating) as iterations, so it gets
2N to do the same work. Sinew is timed twice: plain Taubin (``keep_volume=False``, what the
peers do) and the default, which then gives the lost volume back. Prints seconds and each peer's
time relative to Sinew's default (>1: Sinew faster). ``--quick``: popliteus_l only, N=50.
The largest case (soleus_l subdivided to 1.8 M triangles) is left to trimesh, the peer of
the issue's 2 M-triangle goal: PyMeshLab would take minutes there. ``seconds est.``: the
stage's time estimate for the same mesh.

``--estimate``: Sinew alone (N=1000, the default run), the stage's estimate against the time
taken on peroneus_longus_l with each triangle cut into 1, 4, 16, 64 and 121 (16k to 1.96 M
triangles), ``--repeat`` runs each (``--quick``: 16k only, N=50, once).
"""

import statistics

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import best_of, parse_args, print_table, ratio, read_real, split, subdivided  # noqa: E402

from core.smooth import expected_seconds, taubin_smooth  # noqa: E402

#: above this many vertices PyMeshLab is not run (see the docstring)
PYMESHLAB_MAX_VERTICES = 500_000


def estimate(faces, n):
    """The smoothing stage's printed estimate for one surface (core.smooth.expected_seconds, its
    yardstick measured now) for the default run."""
    return expected_seconds([faces], 0.33, -0.331, n, True)


#: the cuts of peroneus_longus_l for ``--estimate`` (each triangle into n²)
ESTIMATE_SPLITS = (1, 2, 4, 8, 11)


def estimate_table(n, splits, repeat):
    """The estimate against the time taken, ``repeat`` runs per size (one table)."""
    v0, f0 = read_real("peroneus_longus_l")
    rows = []
    for cut in splits:
        v, f = split(v0, f0, cut)
        times = []
        expected = estimate(len(f), n)  # measured just before, as the stage does
        for _ in range(repeat):
            t, _ = best_of(lambda: taubin_smooth(v, f, iterations=n))
            times.append(t)
        median = statistics.median(times)
        rows.append([len(f), expected, min(times), median, max(times), median / expected])
    print_table(
        ["triangles", "estimate s", "fastest s", "median s", "slowest s", "median / estimate"],
        rows,
        title=f"the smoothing stage's estimate, N={n}, peroneus_longus_l cut (shared machine, noisy)",
    )


def main():
    args = parse_args(
        __doc__,
        lambda ap: (
            ap.add_argument("--estimate", action="store_true", help="the estimate against the time, 16k-2M"),
            ap.add_argument("--repeat", type=int, default=3),
        ),
    )
    if args.estimate or args.quick:
        estimate_table(
            50 if args.quick else 1000, (1,) if args.quick else ESTIMATE_SPLITS, 1 if args.quick else args.repeat
        )
        if args.estimate:
            return
    import pymeshlab
    import trimesh

    if args.quick:
        n, cases = 50, [("popliteus_l", *read_real("popliteus_l"))]
    else:
        v2, f2 = subdivided(*read_real("soleus_l"), times=2)
        v3, f3 = subdivided(v2, f2)
        n, cases = (
            1000,
            [
                ("vastus_lateralis_l", *read_real("vastus_lateralis_l")),
                (f"soleus_l x16 ({len(f2) // 1000}k triangles)", v2, f2),
                (f"soleus_l x64 ({len(f3) / 1e6:.1f} M triangles)", v3, f3),
            ],
        )
    rows = []
    for name, v, f in cases:
        t_plain, _ = best_of(lambda: taubin_smooth(v, f, iterations=n, keep_volume=False))
        t_sinew, _ = best_of(lambda: taubin_smooth(v, f, iterations=n))
        mesh = trimesh.Trimesh(v.copy(), f, process=False)
        t_trimesh, _ = best_of(lambda: trimesh.smoothing.filter_taubin(mesh, lamb=0.33, nu=0.331, iterations=2 * n))
        t_pml = None
        if len(v) <= PYMESHLAB_MAX_VERTICES:
            ms = pymeshlab.MeshSet()
            ms.add_mesh(pymeshlab.Mesh(v, f))
            t_pml, _ = best_of(lambda: ms.apply_coord_taubin_smoothing(lambda_=0.33, mu=-0.331, stepsmoothnum=n))
        rows.append(
            [
                name,
                len(v),
                t_plain,
                t_sinew,
                estimate(len(f), n),
                t_trimesh,
                "-" if t_pml is None else t_pml,
                ratio(t_sinew, t_plain),
                ratio(t_trimesh, t_sinew),
                "-" if t_pml is None else ratio(t_pml, t_sinew),
            ]
        )
    print_table(
        [
            "mesh",
            "vertices",
            "sinew plain s",
            "sinew s",
            "seconds est.",
            "trimesh s",
            "pymeshlab s",
            "sinew/plain",
            "trimesh/sinew",
            "pymeshlab/sinew",
        ],
        rows,
        title=f"Taubin N={n} (ratios > 1: Sinew faster; shared machine, noisy)",
    )


if __name__ == "__main__":
    main()
