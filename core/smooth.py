"""Stage 1: Taubin λ|μ smoothing (paper 3.3; defaults from Appendix B).

Uniform ("umbrella") Laplacian weights as in Taubin's paper: each step moves a vertex
towards the mean of its edge neighbours, ``x += f * (mean(neighbours) - x)``, with
``f = λ`` then ``f = μ``. Vertex order and count never change, so attachment indices stay
valid. The two steps are two sparse mat-vec products over all coordinates at once.
"""
import time
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from .errors import SinewError
from .mesh import as_surface, signed_volume, vertex_adjacency_matrix

LAMBDA = 0.33
MU = -0.331
ITERATIONS = 1000
#: the report warns when smoothing changes an object's volume by more than this (percent):
#: fine meshes change by < 0.5 %, coarse small ones (popliteus, 1.5k vertices) by ~4 %.
VOLUME_WARNING_PERCENT = 1.0


@dataclass
class SmoothResult:
    iterations: int
    lam: float
    mu: float
    moved_vertices: int
    max_displacement_mm: float
    volume_before_mm3: float
    volume_after_mm3: float
    volume_change_percent: float
    vertices: int = 0
    faces: int = 0
    seconds: float = 0.0
    warning: str = None

    def as_dict(self):
        return asdict(self)


def _mask(indices, n, what):
    mask = np.zeros(n, dtype=bool)
    if indices is None:
        return mask
    idx = np.asarray(indices)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise SinewError(f"{what} mask has {idx.shape[0]} entries for {n} vertices", stage="smooth")
        return idx.copy()
    idx = idx.astype(np.int64).reshape(-1)
    if len(idx) and (idx.min() < 0 or idx.max() >= n):
        raise SinewError(f"{what} vertex indices out of range 0..{n - 1}", stage="smooth")
    mask[idx] = True
    return mask


def taubin_smooth(vertices, faces, *, lam=LAMBDA, mu=MU, iterations=ITERATIONS, fixed=None, subset=None,
                  volume_warning_percent=VOLUME_WARNING_PERCENT):
    """Smooth a triangle surface; returns ``(new_vertices, SmoothResult)``.

    ``fixed``: vertices that stay in place (indices or a boolean mask).
    ``subset``: if given, only these vertices move; the rest act as fixed boundary, which is
    how the tendon stage smooths the part it generated.
    """
    start = time.perf_counter()
    v, f = as_surface(vertices, faces, stage="smooth")
    if not (0 < lam and mu < -lam):
        raise SinewError(f"Taubin needs 0 < λ < -μ (got λ={lam}, μ={mu})", stage="smooth")
    if iterations < 0:
        raise SinewError("iterations must be >= 0", stage="smooth")
    n = len(v)
    movable = ~_mask(fixed, n, "fixed")
    if subset is not None:
        movable &= _mask(subset, n, "subset")
    adjacency = vertex_adjacency_matrix(f, n)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    movable &= degree > 0  # loose vertices have no neighbours to average
    rows = np.flatnonzero(movable)
    # one step x <- x + f (mean(neighbours) - x) as a single sparse operator per factor,
    # restricted to the rows that move: (|rows|, n)
    mean_op = sp.diags(1.0 / degree[rows]) @ adjacency[rows]
    keep = sp.csr_matrix((np.ones(len(rows)), (np.arange(len(rows)), rows)), shape=(len(rows), n))
    steps = [((1.0 - factor) * keep + factor * mean_op).tocsr() for factor in (lam, mu)]
    out = v.copy()
    if len(rows) == n:  # the common case: no indexing in the loop
        for _ in range(iterations):
            for step in steps:
                out = step @ out
    elif len(rows):
        for _ in range(iterations):
            for step in steps:
                out[rows] = step @ out
    vol0, vol1 = signed_volume(v, f), signed_volume(out, f)
    change = 100.0 * (vol1 - vol0) / abs(vol0) if vol0 else 0.0
    warning = None
    if abs(change) > volume_warning_percent:
        warning = (f"volume changed by {change:+.2f} % (> {volume_warning_percent:g} %): "
                   f"the mesh is coarse for {iterations} iterations")
    disp = np.linalg.norm(out - v, axis=1)
    return out, SmoothResult(iterations=int(iterations), lam=float(lam), mu=float(mu),
                             moved_vertices=int((disp > 0).sum()), max_displacement_mm=float(disp.max(initial=0)),
                             volume_before_mm3=vol0, volume_after_mm3=vol1, volume_change_percent=float(change),
                             vertices=int(n), faces=int(len(f)), seconds=time.perf_counter() - start,
                             warning=warning)


def taubin_smooth_plain(vertices, faces, **options):
    """:func:`taubin_smooth` for worker processes: the result as a plain dict
    (``SmoothResult(**record)`` rebuilds it on the caller's side)."""
    out, result = taubin_smooth(vertices, faces, **options)
    return out, result.as_dict()
