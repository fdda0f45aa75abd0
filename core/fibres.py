"""Muscle fibre directions from a Laplace problem on the tet mesh (paper section 4: what FE users
need next), and fibre lines to show them.

1. **Ends** (:func:`muscle_ends`): the muscle's attachment node sets and its tendon nodes, placed
   along its principal axis (the largest direction of spread of its nodes): sets on the lower half
   of that axis form one end, the others the other end. An end without a set (the data have no
   femur, so the gastrocnemius heads have only their tendon) is *inferred*: the nodes within
   :data:`END_FRACTION` of the axis's extent from that extreme, among the nodes the other end does
   not hold. The end lying more superior is the origin, the other the insertion.
2. **Laplace** (:func:`laplace_fibres`): P1 stiffness matrix of the tets (assembled at once with
   scipy.sparse), ``u = 0`` on the origin nodes and ``1`` on the insertion nodes, solved for the
   rest; the fibre of a tet is its normalised ``grad u``, which runs from origin to insertion by
   construction. The field is then smoothed (tet -> volume-weighted node average -> tet mean,
   ``fibre_smoothing`` times) and normalised again. Tets with no gradient (a piece the Laplace
   problem does not reach) get the origin -> insertion axis.
3. **Report**: the mean angle between the fibres and the origin -> insertion axis (volume
   weighted, fibres taken without sign) and the share pointing towards the insertion.
4. **Lines** (:func:`fibre_lines`): streamlines through the tet field from seeds spread over the
   muscle, followed both ways in steps of the median edge until they are farther than one step
   from every tet's centre (they left the mesh); a few hundred polylines per muscle for Blender.
"""

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from .dataset import ATTACHMENT_PREFIX as ATTACHMENT
from .dataset import TENDON_GROUP as TENDON
from .errors import SinewError
from .mesh import cross
from .parameters import BY_NAME

END_FRACTION = 0.05  # an inferred end: the nodes within 5 % of the muscle's length from its extreme
SMOOTHING = BY_NAME["fibre_smoothing"].default
LINES = BY_NAME["fibre_lines"].default


@dataclass
class FibreResult:
    origin: list  # node-set keys of the origin, or ["inferred"]
    insertion: list
    origin_nodes: int
    insertion_nodes: int
    mean_angle_deg: float  # between fibre and the origin -> insertion axis
    towards_insertion: float  # share of the volume whose fibre points from origin to insertion
    fallback_elements: int  # tets that got the axis (no gradient)
    axis: list = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {
            "origin": self.origin,
            "insertion": self.insertion,
            "origin_nodes": self.origin_nodes,
            "insertion_nodes": self.insertion_nodes,
            "mean_angle_deg": round(self.mean_angle_deg, 2),
            "towards_insertion": round(self.towards_insertion, 4),
            "fallback_elements": self.fallback_elements,
            "axis": [round(x, 4) for x in self.axis],
        }


def _principal_axis(points):
    d = points - points.mean(axis=0)
    return np.linalg.eigh(d.T @ d)[1][:, -1]


def muscle_ends(
    nodes: np.ndarray,
    tets: np.ndarray,
    node_sets: dict[str, np.ndarray],
    superior: np.ndarray,
    *,
    name: str | None = None,
) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """``(origin node indices, insertion node indices, origin keys, insertion keys)``."""
    used = np.unique(np.asarray(tets, dtype=np.int64))
    if len(used) < 4:
        raise SinewError("too few nodes for fibre directions", obj=name, stage="export")
    axis = _principal_axis(nodes[used])
    t = nodes @ axis
    lo, hi = t[used].min(), t[used].max()
    s = (t - lo) / max(hi - lo, 1e-12)
    ends = {0: ([], []), 1: ([], [])}
    for key, idx in node_sets.items():
        if not len(idx) or not (key.startswith(ATTACHMENT) or key == TENDON):
            continue
        side = int(s[idx].mean() >= 0.5)
        ends[side][0].append(key)
        ends[side][1].append(np.asarray(idx, dtype=np.int64))
    chosen = {side: (keys, np.unique(np.concatenate(sets))) for side, (keys, sets) in ends.items() if sets}
    for side in (0, 1):
        if side not in chosen:
            # from the nodes the other end does not hold: an attachment that covers the far
            # extreme too (the popliteus's to the tibia) would otherwise leave no end of its own
            held = chosen[1 - side][1] if 1 - side in chosen else np.empty(0, dtype=np.int64)
            free = np.setdiff1d(used, held)
            free = free if len(free) else used
            t_free = s[free]
            near = t_free <= t_free.min() + END_FRACTION if side == 0 else t_free >= t_free.max() - END_FRACTION
            chosen[side] = (["inferred"], free[near])
    up = np.asarray(superior, dtype=np.float64)
    height = [nodes[chosen[k][1]].mean(axis=0) @ up for k in (0, 1)]
    o, i = (0, 1) if height[0] >= height[1] else (1, 0)
    origin, insertion = chosen[o][1], chosen[i][1]
    both = np.intersect1d(origin, insertion)
    return (np.setdiff1d(origin, both), np.setdiff1d(insertion, both), chosen[o][0], chosen[i][0])


def _gradients(nodes, tets):
    """Per tet: gradients of the four barycentric functions (k, 4, 3) and volumes (k,)."""
    p = nodes[tets]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    # the inverse of the edge matrix in closed form (its columns are the cross products over the
    # determinant): 20x faster than a batched np.linalg.inv on 100k tets
    g = np.empty((len(tets), 4, 3))
    g[:, 1], g[:, 2], g[:, 3] = cross(e2, e3), cross(e3, e1), cross(e1, e2)
    det = np.einsum("ka,ka->k", e1, g[:, 1])
    safe = np.where(np.abs(det) > 0.0, det, 1.0)
    g[:, 1:] /= safe[:, None, None]
    g[det == 0.0] = 0.0
    g[:, 0] = -g[:, 1:].sum(axis=1)
    return g, np.abs(det) / 6.0


def _conjugate_gradients(a: sp.csr_matrix, b: np.ndarray, inverse_diagonal: np.ndarray, rtol: float, maxiter: int):
    """``(x, info)`` of ``scipy.sparse.linalg.cg(a, b, M=diags(inverse_diagonal), rtol=rtol)``: its
    iteration step by step, the same arithmetic (so the same values), without its LinearOperator
    wrappers, which cost as much as the matrix products on a muscle's few hundred iterations."""
    norm_b = np.linalg.norm(b)
    if norm_b == 0:
        return b, 0
    atol = rtol * norm_b
    x = np.zeros_like(b)
    r = b.copy()
    p, rho_prev = None, None
    for iteration in range(maxiter):
        if np.linalg.norm(r) < atol:
            return x, 0
        z = inverse_diagonal * r
        rho = np.dot(r, z)
        if iteration > 0:
            p *= rho / rho_prev
            p += z
        else:
            p = z.copy()
        q = a @ p
        alpha = rho / np.dot(p, q)
        x += alpha * p
        r -= alpha * q
        rho_prev = rho
    return x, maxiter


def _solve_laplace(kff: sp.csr_matrix, rhs: np.ndarray) -> np.ndarray:
    """The free nodes' values: conjugate gradients with a diagonal preconditioner (the matrix is a
    symmetric positive definite stiffness; 6x faster than a direct solve on a 50k-tet muscle, the
    same values to 1e-10), the direct solve when that does not converge."""
    diagonal = kff.diagonal()
    if (diagonal > 0).all():
        x, info = _conjugate_gradients(kff, rhs, 1.0 / diagonal, 1e-10, 10 * kff.shape[0])
        if info == 0:
            return x
    return spsolve(kff.tocsc(), rhs)


def laplace_fibres(
    nodes: np.ndarray, tets: np.ndarray, origin: np.ndarray, insertion: np.ndarray, *, smoothing: float = SMOOTHING
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tet unit fibre directions (k, 3) and the nodal Laplace solution u (n,)."""
    return _laplace_fibres(nodes, tets, origin, insertion, smoothing)[:3]


def _laplace_fibres(nodes, tets, origin, insertion, smoothing):
    """``laplace_fibres``'s ``(fibres, u, no gradient)`` and the tets' volumes."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    n = len(nodes)
    g, vol = _gradients(nodes, tets)
    ke = vol[:, None, None] * np.einsum("kia,kja->kij", g, g)
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    k = sp.csr_matrix((ke.ravel(), (rows, cols)), shape=(n, n))
    u = np.zeros(n)
    fixed = np.zeros(n, dtype=bool)
    fixed[origin] = True
    fixed[insertion] = True
    u[insertion] = 1.0
    # pieces of the mesh with no end node would make the system singular: hold them at 0
    _, piece = connected_components(k, directed=False)
    held = np.zeros(piece.max() + 1, dtype=bool)
    held[piece[fixed]] = True
    fixed |= ~held[piece]
    free = np.flatnonzero(~fixed)
    if len(free):
        k_free = k[free]
        kff = k_free[:, free].tocsr()
        rhs = -(k_free @ u)  # u is 0 on the free nodes: the fixed columns' products alone
        u[free] = _solve_laplace(kff, rhs)
    grad = np.einsum("ki,kia->ka", u[tets], g)
    flat = tets.ravel()
    acc = np.empty((n, 3))
    for _ in range(smoothing):  # volume-weighted sums at the nodes, then each tet's mean of its 4
        weighted = grad * vol[:, None]
        for a in range(3):
            acc[:, a] = np.bincount(flat, np.repeat(weighted[:, a], 4), minlength=n)
        corners = acc[tets]
        grad = (corners[:, 0] + corners[:, 1] + corners[:, 2] + corners[:, 3]) / 4
    length = np.linalg.norm(grad, axis=1)
    ok = length > 1e-9 * max(np.abs(grad).max(), 1e-300)
    fibres = np.zeros_like(grad)
    fibres[ok] = grad[ok] / length[ok, None]
    return fibres, u, ~ok, vol


def muscle_fibres(
    nodes: np.ndarray,
    tets: np.ndarray,
    node_sets: dict[str, np.ndarray],
    superior: np.ndarray,
    *,
    smoothing: float = SMOOTHING,
    name: str | None = None,
) -> tuple[np.ndarray, np.ndarray, FibreResult]:
    """``(fibres (k, 3), u (n,), FibreResult)`` for one muscle part."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    origin, insertion, o_keys, i_keys = muscle_ends(nodes, tets, node_sets, superior, name=name)
    if not len(origin) or not len(insertion):
        raise SinewError("no separate origin and insertion nodes for fibre directions", obj=name, stage="export")
    fibres, u, fallback, vol = _laplace_fibres(nodes, tets, origin, insertion, smoothing)
    axis = nodes[insertion].mean(axis=0) - nodes[origin].mean(axis=0)
    axis /= max(np.linalg.norm(axis), 1e-12)
    fibres[fallback] = axis
    cos = fibres @ axis
    angle = np.degrees(np.arccos(np.clip(np.abs(cos), 0.0, 1.0)))
    result = FibreResult(
        o_keys,
        i_keys,
        int(len(origin)),
        int(len(insertion)),
        float((angle * vol).sum() / vol.sum()),
        float(vol[cos > 0].sum() / vol.sum()),
        int(fallback.sum()),
        axis.tolist(),
    )
    return fibres, u, result


def fibre_lines(
    nodes: np.ndarray, tets: np.ndarray, fibres: np.ndarray, *, count: int = LINES, seed: int = 0
) -> list[np.ndarray]:
    """Up to ``count`` polylines (each an (m, 3) array, m >= 2) following the fibre field from
    seeds at random tets, both ways, until they leave the mesh."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    centroids = nodes[tets].mean(axis=1)
    edges = np.linalg.norm(nodes[tets[:, 0]] - nodes[tets[:, 1]], axis=1)
    # a line ends a step from the last tet's centre, as with half steps and a reach of two of them
    # before: half the points and tree queries (the whole leg's 38 muscles, 200 lines each:
    # 2.4-3.1 -> 1.8-2.2 s, taking turns in one process)
    step = float(np.median(edges))
    tree = cKDTree(centroids)
    rng = np.random.default_rng(seed)
    seeds = centroids[rng.choice(len(tets), size=min(count, len(tets)), replace=False)]
    extent = float(np.ptp(centroids, axis=0).max())
    max_steps = int(np.ceil(2 * extent / step))
    halves = []
    for sign in (1.0, -1.0):
        p = seeds.copy()
        alive = np.arange(len(p))  # the seeds whose line is still inside the mesh
        path = [p.copy()]
        for _ in range(max_steps):
            d, idx = tree.query(p[alive])
            inside = d <= step  # else it left the mesh: that line ends
            alive, idx = alive[inside], idx[inside]
            if not len(alive):
                break
            p[alive] += sign * step * fibres[idx]
            path.append(p.copy())
        halves.append(np.stack(path, axis=1))  # (seeds, steps, 3)
    lines = []
    for forward, backward in zip(*halves):
        line = np.vstack([backward[::-1], forward[1:]])
        keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9])
        line = line[keep]
        if len(line) >= 2:
            lines.append(line)
    return lines
