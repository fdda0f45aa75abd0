"""Attachment and tendon regions as grown convex hulls, and tet node sets from them (paper 3.8, eq. 8).

Attachments and tendons arrive as vertex indices into a muscle's surface. Stages that change
topology (booleans, remeshing, tet meshing) invalidate indices, so before any of them each index
set is turned into geometry:

1. positions of the indexed vertices (from the smoothed surface, same vertex order as the file),
2. their convex hull (scipy's Qhull, in place of the paper's CGAL hull),
3. grown by a raw offset ``v' = v + grow * n_v`` along the hull's vertex normals, so points that
   lay on the original patch but moved by rounding or remeshing still fall inside,
4. the convex hull of the grown vertices, so the region stays exactly convex and
   :func:`points_inside` can use half-space tests (eq. 8's ``inside(v, AS)``, done with Carve in
   the paper).

Degenerate index sets: an attachment patch can be flat (a planar end cap), a line, a single vertex,
or have fewer than 4 vertices. Such a set is thickened first: along every principal direction in
which the points have (almost) no extent, copies at ``+-`` :data:`FLAT_THICKNESS` are added, so the
hull is always a closed solid; the grow offset then works as usual. An empty set is an error.
"""

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .dataset import ATTACHMENT_PREFIX, TENDON_GROUP, SurfaceObject
from .errors import SinewError
from .mesh import cross
from .parameters import BY_NAME

GROW_MM = BY_NAME["hull_grow"].default

FLAT_THICKNESS = 1e-3  # mm, half-thickness given to a flat / linear / point set
_FLAT_RELATIVE = 1e-6  # a principal extent below this fraction of the largest counts as flat
_INSIDE_TOLERANCE = 1e-9  # mm; points on the hull surface count as inside
#: point-plane products evaluated per block: blocks that stay in the cache (2^16: a fifth of the
#: time of 2^20 on gastrocnemius_medial_head_l's tendon hull, 11k points by 1.1k planes)
_CHUNK = 1 << 16


def region_hull(
    vertices: np.ndarray, indices: np.ndarray, *, grow: float = GROW_MM, name: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Grown convex hull of ``vertices[indices]``: ``(hv (h,3) float64, hf (k,3) int64)``, outward faces.

    ``grow`` is the raw offset in mm (paper: lambda); 0 gives the plain hull.
    """
    v = np.asarray(vertices, dtype=np.float64)
    idx = np.unique(np.asarray(indices, dtype=np.int64).reshape(-1))
    if len(idx) == 0:
        raise SinewError("attachment/tendon region has no vertices", obj=name, stage="hulls")
    if idx[0] < 0 or idx[-1] >= len(v):
        raise SinewError(f"region vertex indices out of range 0..{len(v) - 1}", obj=name, stage="hulls")
    if not grow >= 0:
        raise SinewError(f"hull growth must be >= 0 mm, got {grow}", obj=name, stage="hulls")
    hv, hf = _convex_hull(_thicken(v[idx]), name)
    if grow > 0:
        hv, hf = _convex_hull(hv + grow * _angle_weighted_normals(hv, hf), name)
    return hv, hf


def _planes(hv, hf):
    """Unit outward normals and offsets of a convex hull's face planes (sliver faces dropped)."""
    hv = np.asarray(hv, dtype=np.float64)
    hf = np.asarray(hf, dtype=np.int64)
    n = cross(hv[hf[:, 1]] - hv[hf[:, 0]], hv[hf[:, 2]] - hv[hf[:, 0]])
    length = np.linalg.norm(n, axis=1)
    keep = length > 1e-12 * max(float(np.ptp(hv, axis=0).max()), 1.0) ** 2  # sliver faces have no plane
    n = n[keep] / length[keep, None]
    return n, np.einsum("ij,ij->i", n, hv[hf[keep, 0]])


def points_inside(hv: np.ndarray, hf: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Boolean mask: which ``points`` lie inside (or on) the convex hull ``(hv, hf)``.

    Exact for convex hulls such as :func:`region_hull` returns: a point is inside when it is on the
    inner side of every face plane.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mask = np.zeros(len(p), dtype=bool)
    if len(p) == 0 or len(hf) == 0:
        return mask
    hv = np.asarray(hv, dtype=np.float64)
    n, offset = _planes(hv, hf)
    normals = np.ascontiguousarray(n.T)  # the product with n.T as a view took 3x as long (same bits)
    # only points in the hull's bounding box can be inside: skips most of a muscle's nodes
    lo, hi = hv.min(axis=0) - _INSIDE_TOLERANCE, hv.max(axis=0) + _INSIDE_TOLERANCE
    candidates = np.flatnonzero(((p >= lo) & (p <= hi)).all(axis=1))
    step = max(1, _CHUNK // max(len(n), 1))
    for start in range(0, len(candidates), step):
        c = candidates[start : start + step]
        mask[c] = (p[c] @ normals - offset <= _INSIDE_TOLERANCE).all(axis=1)
    return mask


def _nearest_outside(hv, hf, points, count):
    """The ``count`` points closest to the convex hull (largest plane excess smallest)."""
    n, offset = _planes(hv, hf)
    normals = np.ascontiguousarray(n.T)
    p = np.asarray(points, dtype=np.float64)
    excess = np.empty(len(p))
    step = max(1, _CHUNK // max(len(n), 1))
    for start in range(0, len(p), step):
        excess[start : start + step] = (p[start : start + step] @ normals - offset).max(axis=1)
    return np.argsort(excess, kind="stable")[:count]


def node_sets(nodes: np.ndarray, hulls: dict[str, list | tuple], *, min_nodes: int = 0) -> dict[str, np.ndarray]:
    """``{name: int64 indices of the nodes inside that region}`` (eq. 8).

    ``hulls`` maps a set name (``"attachment:tibia_l"``, ``"tendon"``) to one hull ``(hv, hf)`` or
    to a list of hulls whose union forms the set (several tendons, two patches on one bone).
    ``min_nodes``: a region smaller than the tet spacing can hold no node, and an attachment
    without nodes binds nothing; such a region gets its ``min_nodes`` nearest nodes instead
    (3 non-collinear nodes hold a part).
    """
    out = {}
    for name, value in hulls.items():
        regions = value if isinstance(value, list) else [value]
        inside = np.zeros(len(nodes), dtype=bool)
        for hv, hf in regions:
            found = points_inside(hv, hf, nodes)
            if found.sum() < min_nodes:
                found[_nearest_outside(hv, hf, nodes, min_nodes)] = True
            inside |= found
        out[name] = np.flatnonzero(inside).astype(np.int64)
    return out


MIN_ATTACHMENT_NODES = 3


def object_hulls(
    obj: SurfaceObject, *, vertices: np.ndarray | None = None, grow: float = GROW_MM
) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Hulls of one :class:`core.dataset.SurfaceObject`: ``{"attachment:<bone>": [..], "tendon": [..]}``.

    ``vertices``: the smoothed positions in file order (default: ``obj.vertices``).
    """
    v = obj.vertices if vertices is None else vertices
    if len(v) != len(obj.vertices):
        raise SinewError(
            f"hulls need the vertex list in file order ({len(obj.vertices)} vertices), got {len(v)}",
            obj=obj.name,
            stage="hulls",
        )
    out = {}
    for att in obj.attachments:
        out.setdefault(f"{ATTACHMENT_PREFIX}{att.bone}", []).append(
            region_hull(v, att.vertices, grow=grow, name=obj.name)
        )
    for tendon in obj.tendons:
        out.setdefault(TENDON_GROUP, []).append(region_hull(v, tendon, grow=grow, name=obj.name))
    return out


def _thicken(points):
    """Add offset copies along the directions in which ``points`` are flat, so the hull has volume."""
    centre = points.mean(axis=0)
    # singular values/axes from the 3x3 scatter matrix: an SVD of the (n, 3) points with
    # full_matrices builds an n x n matrix (1 GB for 11k points)
    d = points - centre
    eigenvalues, eigenvectors = np.linalg.eigh(d.T @ d)
    order = np.argsort(eigenvalues)[::-1]
    s = np.sqrt(np.clip(eigenvalues[order], 0.0, None))
    axes = eigenvectors[:, order].T
    flat = s <= _FLAT_RELATIVE * max(s[0], 1e-12)
    if not flat.any():
        return points
    extent = float(np.ptp(points, axis=0).max()) if len(points) > 1 else 0.0
    t = max(FLAT_THICKNESS, 1e-6 * extent)
    out = points
    for axis in axes[flat]:
        out = np.concatenate([out + t * axis, out - t * axis])
    return out


def _convex_hull(points, name):
    """Qhull hull as a compact outward-oriented triangle mesh."""
    try:
        hull = ConvexHull(points)
    except QhullError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else "Qhull failed"
        raise SinewError(f"convex hull failed: {first}", obj=name, stage="hulls")
    faces = hull.simplices.astype(np.int64)
    p = hull.points
    n = cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    inward = np.einsum("ij,ij->i", n, hull.equations[:, :3]) < 0  # Qhull's equations point outward
    faces[inward] = faces[inward][:, [0, 2, 1]]
    used = hull.vertices
    remap = np.full(len(p), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return p[used].copy(), remap[faces]


def _angle_weighted_normals(v, f):
    """Unit vertex normals weighted by the corner angles: unlike a plain average of face normals,
    they do not depend on how Qhull happened to triangulate a large flat facet."""
    fn = cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    vn = np.zeros_like(v)
    for k in range(3):
        a = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        b = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        np.add.at(vn, f[:, k], np.arccos(np.clip(cos, -1.0, 1.0))[:, None] * fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
