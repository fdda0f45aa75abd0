"""Taubin N=1000 (λ=0.33, μ=-0.331): Sinew vs trimesh vs PyMeshLab on the same meshes, same run.

trimesh's ``filter_taubin`` counts single steps (λ, μ alternating) as iterations, so it gets
2N to do the same work. Prints seconds and each peer's time relative to Sinew (>1: Sinew faster).
"""
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from core.smooth import taubin_smooth  # noqa: E402
from core.surface_io import read_surface  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "du_visible_human_female_left_leg"
N = 1000


def subdivided(v, f):
    """Loop-free midpoint subdivision (4 triangles per triangle) to reach 100k+ vertices."""
    from core.mesh import unique_edges
    edges, inv = unique_edges(f)
    mid = v.shape[0] + inv.reshape(-1, 3)
    v2 = np.concatenate([v, v[edges].mean(axis=1)])
    a, b, c = f.T
    ab, bc, ca = mid.T
    f2 = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return v2, f2


def timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main():
    import pymeshlab
    import trimesh
    v, f = read_surface(DATA / "vastus_lateralis_l.ply")
    cases = [("vastus_lateralis_l", v, f)]
    v2, f2 = subdivided(*read_surface(DATA / "soleus_l.ply"))
    v2, f2 = subdivided(v2, f2)
    cases.append((f"soleus_l x16 ({len(v2) // 1000}k vertices)", v2, f2))
    print(f"{'mesh':34s} {'vertices':>9s} {'sinew s':>8s} {'trimesh s':>10s} {'pymeshlab s':>12s} "
          f"{'trimesh/sinew':>14s} {'pymeshlab/sinew':>16s}")
    for name, v, f in cases:
        t_sinew = timed(lambda: taubin_smooth(v, f, iterations=N))
        mesh = trimesh.Trimesh(v.copy(), f, process=False)
        t_trimesh = timed(lambda: trimesh.smoothing.filter_taubin(mesh, lamb=0.33, nu=0.331, iterations=2 * N))
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(v, f))
        t_pml = timed(lambda: ms.apply_coord_taubin_smoothing(lambda_=0.33, mu=-0.331, stepsmoothnum=N))
        print(f"{name:34s} {len(v):9d} {t_sinew:8.2f} {t_trimesh:10.2f} {t_pml:12.2f} "
              f"{t_trimesh / t_sinew:14.2f} {t_pml / t_sinew:16.2f}")


if __name__ == "__main__":
    main()
