"""Stage 1: Taubin λ|μ smoothing (paper 3.3; defaults from Appendix B), then keeping the volume.

Uniform ("umbrella") Laplacian weights as in Taubin's paper: each step moves a vertex
towards the mean of its edge neighbours, ``x += f * (mean(neighbours) - x)``, with
``f = λ`` then ``f = μ``. Vertex order and count never change, so attachment indices stay
valid. N iterations multiply the vertices by a polynomial of degree 2N in the Laplacian
(Taubin's transfer function); it is evaluated from its Chebyshev series, which for N=1000 needs
about 80 sparse mat-vec products over all coordinates at once instead of the 2000 of the steps
(the same vertices to ~1e-10 mm; few iterations still run step by step).

Keeping the volume (``keep_volume``, parameter ``smooth_keep_volume``, on by default) departs
from the paper. With λ=0.33, μ=-0.331 the filter passes only frequencies below
k = 1/λ + 1/μ ≈ 0.009 of the uniform Laplacian; it removes the high band (noise, the staircase of
thick slices) completely and damps a middle band partly. On a small or coarse object the middle
band is the shape itself, so 1000 iterations shrink it: on ``../shared/data``, the lateral
collateral ligament by 48 %, the gemelli by 25-26 %, extensor hallucis longus by 20 % (fine
muscles by < 0.5 %). What is lost is broad: every vertex of a thin muscle went inwards along
its normal by about the same amount, while on a staircase the displacement alternates (convex
step edges in, concave ones out) every few vertices. So after the iterations each vertex's
displacement along its normal is averaged over its neighbourhood (``RESTORE_AVERAGING_STEPS``
steps ``s <- (s + mean(s of neighbours)) / 2``, a low-pass that cancels the alternating part)
and given back along the normals; a uniform offset along the normals, solved exactly (the
volume is a cubic in the offset), closes the remaining gap. Measured against the original
surfaces (tests/core/test_smooth_volume.py, README): the volume is kept to 1e-8 (relative), the
result lies nearer its input than plain Taubin's (gemellus inferior, mean 0.71 -> 0.40 mm), and
the staircase of a 1 x 1 x 4 mm scan-like surface goes as with plain Taubin (mean distance to
the original 0.32 -> 0.14 mm on tibialis anterior, plain Taubin 0.15). A uniform offset alone keeps the
volume as well but puts it back where none was lost: 5.5-10.7 mm on 300-vertex versions of
tibialis anterior, soleus and tibia, and the gemellus ends 0.52 mm from its input on average
instead of 0.40.

The stage checks its own output: iterations that change the volume by more than
``max_volume_change_percent`` (a small object collapsing to a point: 1000 iterations leave a
42-vertex sphere 0.01 % of its volume) or grow it by more than ``max_volume_growth_percent``
raise a :class:`SinewError` instead of passing garbage on, and so does a volume that could not
be kept. Growth is the sign of too many iterations: the filter's gain is slightly above 1 at the
lowest frequencies, so N=100000 grows the intermediate cuneiform by 63 % (+2.5 % at N=10000,
-1.9 % at N=1000), and keeping the volume then shrinks the inflated shape back uniformly. A bound
on the distance to the input cannot tell that from a good result: the cuneiform at N=100000 ends
at most 0.25 equivalent-sphere radii from its input, the gemellus inferior at the default N=1000
0.23 (mean 0.074 and 0.080).
"""

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import scipy.fft
import scipy.sparse as sp

from .errors import SinewError
from .mesh import as_surface, cross, spatial_order, vertex_adjacency_matrix
from .parameters import BY_NAME

LAMBDA = BY_NAME["smooth_lambda"].default
MU = BY_NAME["smooth_mu"].default
ITERATIONS = BY_NAME["smooth_iterations"].default
KEEP_VOLUME = BY_NAME["smooth_keep_volume"].default
#: the report warns when smoothing changes an object's volume by more than this (percent):
#: with plain Taubin fine meshes change by < 0.5 %, coarse small ones (popliteus, 1.5k vertices) by ~4 %
VOLUME_WARNING_PERCENT = BY_NAME["smooth_volume_warning"].default
MAX_VOLUME_CHANGE_PERCENT = BY_NAME["smooth_max_volume_change"].default
MAX_VOLUME_GROWTH_PERCENT = BY_NAME["smooth_max_volume_growth"].default
#: averaging steps on the normal displacement before it is given back. Measured on scan-like
#: surfaces (1 x 1 x 2.5/4/6 mm) of eight real structures: 30 steps give the smallest distance to
#: the original but bring back a little staircase on flat faces (area within 10° of the slice
#: plane: gemellus 15.4 % against 13.4 % after plain Taubin), 50 steps keep that at plain
#: Taubin's level with distances within 0.01-0.02 mm of 30's, 80 drift back towards plain Taubin.
RESTORE_AVERAGING_STEPS = 50
#: the kept volume must be this close to the input's (relative; it is met to ~1e-13)
VOLUME_TOLERANCE = 1e-6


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
    keep_volume: bool = False
    #: the λ|μ iterations' own volume change, before any was given back
    taubin_volume_change_percent: float = 0.0
    #: how far the volume keeping moved vertices along their normals (mean, max, the uniform part)
    restore_mean_mm: float = 0.0
    restore_max_mm: float = 0.0
    restore_uniform_mm: float = 0.0

    def as_dict(self) -> dict[str, object]:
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


#: Chebyshev coefficients of the filter below this (relative to its gain 1 at frequency 0) are
#: dropped: the smoothed vertices then differ from the step-by-step iterations' by ~1e-13 of the
#: object's size (tests/core/test_smooth.py)
CHEBYSHEV_TOLERANCE = 1e-14


def _filter_chebyshev(lam, mu, iterations):
    """Chebyshev coefficients of Taubin's filter, or None when they would not save steps.

    N iterations of the two steps multiply the vertices by the polynomial
    f(K) = ((I - λK)(I - μK))^N of the uniform Laplacian K = I - mean (Taubin's transfer
    function), whose spectrum lies in [0, 2] (the mean over neighbours is a stochastic matrix).
    f is smooth there (1 at 0, ~0 beyond the pass band), so its Chebyshev series in K - I
    converges fast: N=1000 needs 80 terms where the iterations take 2000 mat-vec products."""
    n = 64
    while n < 2 * iterations:
        k = np.cos(np.pi * (np.arange(n) + 0.5) / n) + 1.0  # Chebyshev points of [0, 2]
        values = ((1.0 - lam * k) * (1.0 - mu * k)) ** iterations
        c = scipy.fft.dct(values, type=2) / n
        c[0] /= 2.0
        tail = np.abs(c[n // 2 :]).max()
        # the coefficients' own rounding, ~n eps of the largest value, can stay above the
        # tolerance: from N = 20000 (λ=0.33, μ=-0.331) the tail levels off at 2-5e-14, and the
        # iterations themselves ran instead, 2N products (40000 for 20000, against ~330)
        floor = max(CHEBYSHEV_TOLERANCE, n * np.finfo(np.float64).eps * float(np.abs(values).max()))
        if tail < floor:
            tolerance = CHEBYSHEV_TOLERANCE if tail < CHEBYSHEV_TOLERANCE else floor
            return c[: np.flatnonzero(np.abs(c) >= tolerance).max() + 1]
        n *= 2
    return None


#: the yardstick of the stage's time estimate (:func:`seconds_per_face_and_product`): a torus of
#: this many rows and columns of quads, 16,200 triangles (0.07 s to smooth on an idle machine)
YARDSTICK_GRID = 90
#: surfaces of more triangles than this take longer per triangle and product than the yardstick:
#: their vectors and matrix outgrow the cache. Smoothed in space order (taubin_smooth), real
#: surfaces cut or subdivided to 260k-2 M triangles take 1.0-1.5x the yardstick's time, the
#: larger the slower (16k and 65k: 1.0x): 1.25x keeps the estimate within 25 % of all of them
IN_CACHE_FACES = 150_000
OUT_OF_CACHE_FACTOR = 1.25


def yardstick_surface() -> tuple[np.ndarray, np.ndarray]:
    """The torus the time estimate smooths (:data:`YARDSTICK_GRID`), its vertices shuffled: in
    grid order each product reads neighbours next to each other in memory, and took 0.75x the
    time per triangle of a real surface of that size."""
    n = YARDSTICK_GRID
    i, j = (k.ravel() for k in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    a, b = 2 * np.pi * i / n, 2 * np.pi * j / n
    radius = 20.0 + 8.0 * np.cos(b)
    place = np.random.default_rng(0).permutation(n * n)  # grid point -> vertex index

    def vertex(row, column):
        return place[(row % n) * n + column % n]

    vertices = np.empty((n * n, 3))
    vertices[place] = np.column_stack([radius * np.cos(a), radius * np.sin(a), 8.0 * np.sin(b)])
    corner, diagonal = vertex(i, j), vertex(i + 1, j + 1)
    faces = np.concatenate(
        [np.column_stack([corner, vertex(i + 1, j), diagonal]), np.column_stack([corner, diagonal, vertex(i, j + 1)])]
    )
    return vertices, faces


def seconds_per_face_and_product() -> float:
    """Seconds per input triangle and mat-vec product (:func:`mat_vec_products`) on this machine
    now: the default smoothing of :func:`yardstick_surface`, timed (the faster of two runs)."""
    vertices, faces = yardstick_surface()
    products = mat_vec_products(LAMBDA, MU, ITERATIONS, True)
    best = float("inf")
    for _ in range(2):
        start = time.perf_counter()
        taubin_smooth(vertices, faces)
        best = min(best, time.perf_counter() - start)
    return best / (len(faces) * products)


def expected_seconds(
    face_counts: list[int],
    lam: float,
    mu: float,
    iterations: int,
    keep_volume: bool,
    workers: int = 1,
    serial_products: float = 0.0,
    unit: float | None = None,
) -> float:
    """The stage's time estimate for surfaces of ``face_counts`` triangles in ``workers``
    processes: each surface's products (:func:`mat_vec_products`) at this machine's speed now
    (:func:`seconds_per_face_and_product`; a fitted constant, 9e-8 s with other work running, said
    3-4x the time an idle machine took), the surfaces shared out over the workers, the largest
    alone at least; plus ``serial_products`` per triangle of all surfaces, the caller's own work
    one surface after another (reading and writing them). ``unit``: seconds per triangle and
    product, measured now when None."""
    if not face_counts:
        return 0.0
    unit = seconds_per_face_and_product() if unit is None else unit
    products = mat_vec_products(lam, mu, iterations, keep_volume)
    each = [unit * products * n * (OUT_OF_CACHE_FACTOR if n > IN_CACHE_FACES else 1.0) for n in face_counts]
    return max(sum(each) / max(workers, 1), max(each)) + unit * serial_products * sum(face_counts)


#: the rest of the work in the same units, each phase timed against the products of the same run
#: (16k-1.8 M triangles): the operator (the adjacency's edge sort), the volumes before and after
#: with their checks; the give-back's 50 averaging steps (one column each, ~0.5 product) and the
#: rest of it (the normals, the volume's cubic, the volume after, the displacements)
SETUP_PRODUCTS, VOLUME_PRODUCTS, AVERAGING_PRODUCTS, OFFSET_PRODUCTS = 25, 20, 25, 30


def mat_vec_products(lam: float, mu: float, iterations: int, keep_volume: bool, *, series=False) -> int:
    """The cost of :func:`taubin_smooth` in products of the mean over the neighbours with the
    (n, 3) vertices: what the stage's time estimate scales with the triangle count.
    ``series``: the filter's Chebyshev coefficients when already computed."""
    if series is False:
        series = _filter_chebyshev(lam, mu, iterations)
    products = 2 * iterations if series is None else len(series)
    return products + SETUP_PRODUCTS + VOLUME_PRODUCTS + (AVERAGING_PRODUCTS + OFFSET_PRODUCTS if keep_volume else 0)


class _Progress:
    """The fraction of :func:`taubin_smooth` done, in the units of :func:`mat_vec_products`, for
    a ``progress(fraction)`` callback (None: nothing is reported)."""

    def __init__(self, report, total):
        self.report, self.total, self.done = report, max(total, 1), 0.0

    def advance(self, products):
        self.done += products
        if self.report is not None:
            self.report(min(self.done / self.total, 1.0))


def _apply_chebyshev(mean_op, x, coefficients, progress):
    """sum_k c_k T_k(K - I) x with K - I = -mean_op, by the three-term recurrence
    T_k+1 = 2 (K - I) T_k - T_k-1 (stable: the spectrum of K - I lies in [-1, 1])."""
    centre = x.mean(axis=0)  # f(K) keeps constants exactly; the truncated series nearly
    previous = x - centre
    current = -(mean_op @ previous)
    out = coefficients[0] * previous + coefficients[1] * current
    twice = -2.0 * mean_op  # 2 (K - I)
    scaled = np.empty_like(out)
    for c in coefficients[2:]:
        following = twice @ current
        following -= previous
        previous, current = current, following
        out += np.multiply(current, c, out=scaled)
        progress.advance(1)
    return out + centre


#: faces per block in the volume polynomial, which bounds its temporaries (~100 MB)
FACE_BLOCK = 1 << 18


def _area_normals(v, f):
    """Unit vertex normals weighted by face area: the direction in which moving a vertex changes
    the enclosed volume fastest."""
    fn = cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    corners = f.ravel()
    vn = np.stack([np.bincount(corners, weights=np.repeat(fn[:, c], 3), minlength=len(v)) for c in range(3)], axis=1)
    length = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, length, out=np.zeros_like(vn), where=length > 0)


def _volume_polynomial(v, f, direction, apex):
    """Coefficients (t³, t², t, 1) of the volume of ``v + t * direction``: the cones from ``apex``
    over the faces (the enclosed volume when the surface is closed)."""
    coefficients = np.zeros(4)
    for first in range(0, len(f), FACE_BLOCK):
        block = f[first : first + FACE_BLOCK]
        a, b, c = (v[block[:, k]] - apex for k in range(3))
        wa, wb, wc = (direction[block[:, k]] for k in range(3))
        bc, ca, ab = cross(b, c), cross(c, a), cross(a, b)
        coefficients[3] += np.einsum("ij,ij->", a, bc)
        coefficients[2] += np.einsum("ij,ij->", wa, bc) + np.einsum("ij,ij->", wb, ca) + np.einsum("ij,ij->", wc, ab)
        del bc, ca, ab
        wbc, wca = cross(wb, wc), cross(wc, wa)
        coefficients[1] += (
            np.einsum("ij,ij->", a, wbc) + np.einsum("ij,ij->", b, wca) + np.einsum("ij,ij->", c, cross(wa, wb))
        )
        coefficients[0] += np.einsum("ij,ij->", wa, wbc)
    return coefficients / 6.0


def _cone_volume(v, f, apex):
    return float(
        sum(
            np.einsum("ij,ij->", v[block[:, 0]] - apex, cross(v[block[:, 1]] - apex, v[block[:, 2]] - apex))
            for block in (f[i : i + FACE_BLOCK] for i in range(0, len(f), FACE_BLOCK))
        )
        / 6.0
    )


def _offset_for_volume(v, f, direction, apex, target):
    """The t nearest 0 with volume(v + t * direction) = target (the volume is a cubic in t);
    None when there is none."""
    cubic = _volume_polynomial(v, f, direction, apex)
    cubic[3] -= target
    if not np.isfinite(cubic).all() or not np.any(cubic[:3]):
        return None
    roots = np.roots(np.trim_zeros(cubic, "f"))
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
    if not len(real):
        return None
    t = float(real[np.argmin(np.abs(real))])
    # the root must give the volume: a check against rounding in an ill-conditioned cubic
    return t if abs(np.polyval(cubic, t)) <= VOLUME_TOLERANCE * abs(target) else None


def _give_back_volume(v_in, v_out, f, movable, average, apex, target, progress):
    """Move the movable vertices of ``v_out`` along their normals: the low-passed normal
    displacement from ``v_in``, then a uniform offset to reach the ``target`` volume.
    Returns (vertices, per-vertex offset in mm, the uniform part in mm) or None."""
    normal = _area_normals(v_out, f)
    inward = np.einsum("ij,ij->i", v_in - v_out, normal)  # 0 where nothing moved
    for _ in range(RESTORE_AVERAGING_STEPS):
        inward = 0.5 * (inward + average @ inward)
        progress.advance(AVERAGING_PRODUCTS / RESTORE_AVERAGING_STEPS)
    inward[~movable] = 0.0
    out = v_out + inward[:, None] * normal
    # the uniform part moves along the same normals: the give-back hardly turns them, and the
    # cubic is exact for any direction
    normal[~movable] = 0.0
    uniform = _offset_for_volume(out, f, normal, apex, target)
    if uniform is None or not np.isfinite(uniform):
        return None
    out += uniform * normal
    return out, np.linalg.norm(out - v_out, axis=1), uniform


def taubin_smooth(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    lam: float = LAMBDA,
    mu: float = MU,
    iterations: int = ITERATIONS,
    fixed: np.ndarray | None = None,
    subset: np.ndarray | None = None,
    keep_volume: bool = KEEP_VOLUME,
    volume_warning_percent: float = VOLUME_WARNING_PERCENT,
    max_volume_change_percent: float = MAX_VOLUME_CHANGE_PERCENT,
    max_volume_growth_percent: float = MAX_VOLUME_GROWTH_PERCENT,
    name: str | None = None,
    progress: Callable[[float], None] | None = None,
) -> tuple[np.ndarray, SmoothResult]:
    """Smooth a triangle surface; returns ``(new_vertices, SmoothResult)``.

    ``fixed``: vertices that stay in place (indices or a boolean mask).
    ``subset``: if given, only these vertices move; the rest act as fixed boundary, which is
    how the tendon stage smooths the part it generated. Keeping the volume moves only the
    vertices that smoothing may move.
    ``keep_volume``: give the volume the iterations lost back (module docstring); False is the
    paper's plain Taubin. The volume is that of the cones from the input's centroid over the
    faces: the enclosed volume for a closed surface, a stand-in for an open one.
    """
    start = time.perf_counter()
    v, f = as_surface(vertices, faces, name=name, stage="smooth")
    if not (0 < lam and mu < -lam):
        raise SinewError(f"Taubin needs 0 < λ < -μ (got λ={lam}, μ={mu})", obj=name, stage="smooth")
    if iterations < 0:
        raise SinewError("iterations must be >= 0", obj=name, stage="smooth")
    n = len(v)
    movable = ~_mask(fixed, n, "fixed")
    if subset is not None:
        movable &= _mask(subset, n, "subset")
    order = None
    if len(f) > IN_CACHE_FACES:
        # out of the cache the products' gathers follow the vertex order. In space order (faces
        # by their first corner) soleus_l subdivided to 1.8 M triangles, whose midpoints lie far
        # from their neighbours in memory, smooths in 5.3-5.6 s instead of 6.5-6.9 s, ordering
        # included (4.6 s when given in that order). The vertices go back to the caller's order
        order = spatial_order(v)
        rank = np.empty(n, dtype=np.int64)
        rank[order] = np.arange(n)
        f = rank[f]
        f = np.take(f, np.argsort(f[:, 0], kind="stable"), axis=0)  # take: half the time of f[...]
        v, movable = np.take(v, order, axis=0), movable[order]
    adjacency = vertex_adjacency_matrix(f, n)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    movable &= degree > 0  # loose vertices have no neighbours to average
    rows = np.flatnonzero(movable)
    # the mean over the neighbours, restricted to the rows that move: (|rows|, n)
    mean_op = sp.diags(1.0 / degree[rows]) @ adjacency[rows]
    out = v.copy()
    series = _filter_chebyshev(lam, mu, iterations) if len(rows) else None
    done = _Progress(progress, mat_vec_products(lam, mu, iterations, keep_volume, series=series))
    done.advance(SETUP_PRODUCTS)
    if series is None and len(rows):
        # few iterations: one step x <- x + f (mean(neighbours) - x) as a single sparse
        # operator per factor
        keep = sp.csr_matrix((np.ones(len(rows)), (np.arange(len(rows)), rows)), shape=(len(rows), n))
        steps = [((1.0 - factor) * keep + factor * mean_op).tocsr() for factor in (lam, mu)]
    if series is not None:
        # the iterations' polynomial directly; vertices that stay are rows of the identity
        # (the spectrum stays in [0, 2]: the moving rows' mean is substochastic)
        mean_all = mean_op
        if len(rows) < n:
            spread = sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n, len(rows)))
            mean_all = (spread @ mean_op + sp.diags((~movable).astype(float))).tocsr()
        out = _apply_chebyshev(mean_all, out, series, done)
        out[~movable] = v[~movable]  # exactly, not to the series' 1e-14
    elif len(rows) == n:
        for _ in range(iterations):
            for step in steps:
                out = step @ out
            done.advance(2)
    elif len(rows):
        for _ in range(iterations):
            for step in steps:
                out[rows] = step @ out
            done.advance(2)
    # the volume: cones from the input's centroid (mesh.signed_volume's apex, without its (k, 3, 3)
    # temporaries, which took as long as the smoothing on 2 M triangles)
    apex = np.bincount(f.ravel(), minlength=n) @ v / (3 * len(f))
    vol0, vol1 = _cone_volume(v, f, apex), _cone_volume(out, f, apex)
    taubin_change = 100.0 * (vol1 - vol0) / abs(vol0) if vol0 else 0.0
    if not np.isfinite(out).all() or abs(taubin_change) > max_volume_change_percent:
        what = "collapsed" if taubin_change < 0 else "blew up"
        raise SinewError(
            f"smoothing {what}: {iterations} λ|μ iterations took the volume from {vol0:.3g} to "
            f"{vol1:.3g} mm³ ({taubin_change:+.1f} %, more than the {max_volume_change_percent:g} % "
            "allowed); use fewer iterations (smooth_iterations) or a finer surface",
            obj=name,
            stage="smooth",
        )
    if taubin_change > max_volume_growth_percent:
        raise SinewError(
            f"smoothing distorted the shape: {iterations} λ|μ iterations grew the volume by "
            f"{taubin_change:+.1f} % (more than the {max_volume_growth_percent:g} % allowed, "
            "smooth_max_volume_growth; run that long, Taubin's filter amplifies the lowest "
            "frequencies); use fewer iterations (smooth_iterations)",
            obj=name,
            stage="smooth",
        )
    restore = (0.0, 0.0, 0.0)
    if keep_volume and vol0 and len(rows) and iterations:
        average = mean_op if len(rows) == n else sp.diags(1.0 / np.maximum(degree, 1)) @ adjacency
        done.advance(VOLUME_PRODUCTS)
        kept = _give_back_volume(v, out, f, movable, average, apex, vol0, done)
        if kept is None:
            raise SinewError(
                f"smoothing could not keep the volume ({taubin_change:+.1f} % after the λ|μ "
                "iterations and no offset along the normals restores it); use fewer iterations "
                "(smooth_iterations) or turn smooth_keep_volume off",
                obj=name,
                stage="smooth",
            )
        out, offset, uniform = kept
        restore = (float(offset[rows].mean()), float(offset.max()), float(uniform))
        vol1 = _cone_volume(out, f, apex)
    change = 100.0 * (vol1 - vol0) / abs(vol0) if vol0 else 0.0
    warning = None
    if abs(change) > volume_warning_percent:
        warning = (
            f"volume changed by {change:+.2f} % (> {volume_warning_percent:g} %): "
            f"the mesh is coarse for {iterations} iterations"
        )
    disp = np.linalg.norm(out - v, axis=1)
    if order is not None:
        out[order] = out.copy()
    if progress is not None:
        progress(1.0)
    return out, SmoothResult(
        iterations=int(iterations),
        lam=float(lam),
        mu=float(mu),
        moved_vertices=int((disp > 0).sum()),
        max_displacement_mm=float(disp.max(initial=0)),
        volume_before_mm3=vol0,
        volume_after_mm3=vol1,
        volume_change_percent=float(change),
        vertices=int(n),
        faces=len(f),
        seconds=time.perf_counter() - start,
        warning=warning,
        keep_volume=bool(keep_volume),
        taubin_volume_change_percent=float(taubin_change),
        restore_mean_mm=restore[0],
        restore_max_mm=restore[1],
        restore_uniform_mm=restore[2],
    )
