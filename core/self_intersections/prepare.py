"""Preparing the input (holes, orientation: core.repair) and the seed face (paper eq. 5-7)."""

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .. import mesh
from ..repair import repair_surface
from .records import DEFAULT, SelfIntersectionResult

# ----------------------------------------------------------------------------------------------
# preparing the input: holes, orientation


def _prepare(
    v,
    f,
    close_holes,
    name,
    min_piece_volume=0.0,
    cut_flatness=DEFAULT["cut_flatness"],
    cut_min_area=DEFAULT["cut_min_area"],
):
    """Closed, edge-manifold, consistently and outward oriented (core.repair); else SinewError."""
    res = SelfIntersectionResult()
    v, f, res.repair, res.faces_reoriented = repair_surface(
        v,
        f,
        close_holes=close_holes,
        min_piece_volume=min_piece_volume,
        cut_flatness=cut_flatness,
        cut_min_area=cut_min_area,
        name=name,
    )
    res.holes_closed = res.repair.holes_closed
    return v, f, res


# ----------------------------------------------------------------------------------------------
# the seed (winding numbers: core.mesh)


def _inside_out(v, f):
    """True when even the most outward convex-hull vertex normal (eq. 7) points inward.

    The signed volume cannot tell: an inverted fold larger than the valid part makes it negative.
    """
    face = seed_face(v, f)
    u = v[f[face]].mean(axis=0) - v[f].reshape(-1, 3).mean(axis=0)
    return float(np.dot(mesh.face_normals(v, f[face : face + 1])[0], u)) < 0


def seed_face(vertices: np.ndarray, faces: np.ndarray, candidates: np.ndarray | None = None) -> int:
    """Seed triangle (paper eq. 5-7): among convex-hull vertices, the one whose vertex normal
    points most outward from the centre of mass; returns a face around it.

    ``candidates`` (bool per face) restricts the vertices considered to those of these faces.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    use = np.zeros(len(v), dtype=bool)
    use[f[candidates].ravel() if candidates is not None else f.ravel()] = True
    idx = np.flatnonzero(use)
    try:
        hull = idx[ConvexHull(v[idx]).vertices]
    except (QhullError, ValueError):
        hull = idx
    centre = v[idx].mean(axis=0)  # eq. 5
    vn = mesh.vertex_normals(v, f)  # eq. 6
    u = v[hull] - centre
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    k = np.argmax(np.einsum("ij,ij->i", vn[hull], u))
    best = hull[k]  # eq. 7
    around = np.flatnonzero((f == best).any(axis=1) & (True if candidates is None else candidates))
    # of the faces around it, the one facing most outward: next to a sharp or curled rim (a
    # smoothed cut, before its cap) a face around the best vertex can face inward
    return int(around[np.argmax(mesh.face_normals(v, f[around]) @ u[k])])
