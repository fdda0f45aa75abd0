"""Stage: generate a missing tendon by extruding a muscle's bottom towards the foot (paper 3.4).

The bottom region is grown from the faces around the muscle's lowest vertex through adjacent
faces whose normal is within θ of ``-superior`` (the paper's angle to the transverse plane).
Its vertices move straight down (along ``-superior``, as in the paper) until the lowest one is
level with the top of the foot bone; the region's border is duplicated, the copy stays at the
original position, and the gap between the two loops is filled with rows of vertices every
``row_spacing`` mm. The new part is then Taubin-smoothed with the rest of the muscle fixed.
Where the region's border zigzags (noisy surfaces), faces of the rest can hang below it, in the
way of the straight extrusion; the faces the new part crosses join the region and the extrusion
is redone, until nothing crosses.

Index contract: the first ``len(vertices)`` output vertices are the input vertices in the same
order (attachment indices stay valid). The region's interior vertices keep their index and
move; the original border loop keeps its index *and* its position (it belongs to the rest of
the muscle); the moved copy of the border and the gap rows are appended. Faces keep their
order too: the region's faces are rewired to the moved border, the gap faces are appended.
"""
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import connected_components

from .errors import SinewError
from .mesh import as_surface, edges_of, face_adjacency_matrix, face_normals, topology

STAGE = "tendon"
THETA_DEG = 60.0
ROW_SPACING_MM = 2.0
#: Taubin iterations for the new part: the paper's 1000 (Appendix B); ~0.5 s on a 185 mm tendon
SMOOTH_ITERATIONS = 1000
#: cap vertices this close (mm, along superior) to the foot's top form the foot attachment (the
#: 2 mm the real manifests use for proximity attachments), plus the lowest vertex's neighbours
#: so that a pointed bottom still gives a patch, not a single vertex
ATTACHMENT_BAND_MM = 2.0
_REGION_REPAIR_ROUNDS = 20
_CROSSING_ROUNDS = 10


@dataclass
class TendonResult:
    status: str                     # "generated" | "already_reaches"
    tendon_vertices: np.ndarray     # moved bottom region + gap rows (output indices)
    foot_attachment_vertices: np.ndarray  # cap vertices within ATTACHMENT_BAND_MM of the foot top
    bottom_faces: np.ndarray        # the moved region's faces (indices unchanged from the input)
    gap_faces: np.ndarray           # the appended wall faces
    rows: np.ndarray                # (n_rows, loop) vertex indices, row 0 = original border loop
    row_spacing_mm: float           # measured mean distance between consecutive rows along superior
    row_spacing_min_mm: float
    row_spacing_max_mm: float
    row_step_max_mm: float          # largest 3-D distance between corresponding vertices of two rows
    length_mm: float                # mean length of the wall from the muscle's border to the cap
    moved_mm: float                 # how far the bottom region moved along -superior
    gap_to_bone_mm: float           # lowest point minus foot top, along superior (0 = touching)
    region_faces_grown: int         # faces reached by the θ growth
    region_faces_absorbed: int      # faces added: islands, pinches, faces the extrusion crossed
    theta_deg: float
    smooth: dict = field(default_factory=dict)

    @property
    def tendon_faces(self):
        return np.concatenate([self.bottom_faces, self.gap_faces])

    def as_dict(self):
        return {"status": self.status, "tendon_vertices": int(len(self.tendon_vertices)),
                "foot_attachment_vertices": int(len(self.foot_attachment_vertices)),
                "bottom_faces": int(len(self.bottom_faces)), "gap_faces": int(len(self.gap_faces)),
                "rows": int(len(self.rows)), "loop_vertices": int(self.rows.shape[1]) if self.rows.size else 0,
                "row_spacing_mm": self.row_spacing_mm, "row_spacing_min_mm": self.row_spacing_min_mm,
                "row_spacing_max_mm": self.row_spacing_max_mm, "row_step_max_mm": self.row_step_max_mm,
                "length_mm": self.length_mm,
                "moved_mm": self.moved_mm, "gap_to_bone_mm": self.gap_to_bone_mm,
                "region_faces_grown": self.region_faces_grown,
                "region_faces_absorbed": self.region_faces_absorbed, "theta_deg": self.theta_deg,
                "smooth": self.smooth}


def _unit(superior):
    s = np.asarray(superior, dtype=np.float64).reshape(-1)
    norm = np.linalg.norm(s) if s.shape == (3,) else 0.0
    if not np.isfinite(norm) or norm == 0:
        raise SinewError(f"superior must be a non-zero 3-vector, got {superior!r}", stage=STAGE)
    return s / norm


def foot_top(vertices, superior):
    """Height of the foot bone's top: the largest projection of its vertices on ``superior``."""
    return float((np.asarray(vertices, dtype=np.float64) @ _unit(superior)).max())


def superior_from_tibia(vertices):
    """Unit superior axis from a tibia surface: its principal axis, pointing to the wider end.

    The tibia's proximal end (the plateau) is much wider than its distal end (the plafond with
    the malleolus), so the sign is chosen towards the end whose last 10 % of length has the
    larger spread around the axis.
    """
    v = np.asarray(vertices, dtype=np.float64)
    c = v - v.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    axis = vecs[:, -1]
    t = c @ axis
    radial = np.linalg.norm(c - np.outer(t, axis), axis=1)
    lo, hi = np.quantile(t, [0.1, 0.9])
    if radial[t >= hi].mean() < radial[t <= lo].mean():
        axis = -axis
    return axis


def _region_border(faces, region):
    """Border half-edges (as the region's faces run them) and per-vertex border edge counts."""
    he = edges_of(faces[region])
    key = np.sort(he, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return he[count[inv.reshape(-1)] == 1]


def bottom_region(vertices, faces, superior, theta_deg=THETA_DEG, *, name=None):
    """Boolean face mask of the bottom region, made a disk; returns ``(mask, grown, absorbed)``.

    Growth as in the paper. A concave bottom can leave islands inside the grown region (a dimple
    whose walls are steeper than θ) or make its border touch itself at a vertex; both would stop
    the region from being a disk with one border loop, so islands (every part of the rest except
    its largest piece) and the faces around pinch vertices are added to the region. Other shells
    of a multi-shell surface are left alone.
    """
    v, f = vertices, faces
    s = _unit(superior)
    lowest = int(np.argmin(v @ s))
    seeds = (f == lowest).any(axis=1)
    inside = seeds | (face_normals(v, f) @ -s > np.cos(np.radians(theta_deg)))
    adj = face_adjacency_matrix(f)
    idx = np.flatnonzero(inside)
    _, labels = connected_components(adj[idx][:, idx], directed=False)
    region = np.zeros(len(f), dtype=bool)
    region[idx[np.isin(labels, labels[seeds[idx]])]] = True
    grown = int(region.sum())
    region = _as_disk(f, region, adj, theta_deg, name)
    return region, grown, int(region.sum()) - grown


def _as_disk(f, region, adj, theta_deg, name):
    """``region`` plus its islands and the faces around its pinch vertices, checked to be a disk."""
    region = region.copy()
    _, shells = connected_components(adj, directed=False)
    shell = np.isin(shells, shells[region])
    for _ in range(_REGION_REPAIR_ROUNDS):
        rest = np.flatnonzero(shell & ~region)
        if len(rest) == 0:
            raise SinewError(f"the bottom region (θ={theta_deg:g}°) covers the whole shell; "
                             "use a smaller θ", obj=name, stage=STAGE)
        n_parts, parts = connected_components(adj[rest][:, rest], directed=False)
        if n_parts > 1:
            region[rest[parts != np.argmax(np.bincount(parts))]] = True
        border = _region_border(f, region)
        pinch = np.flatnonzero(np.bincount(border[:, 0], minlength=f.max() + 1) > 1)
        if len(pinch) == 0:
            break
        region |= np.isin(f, pinch).any(axis=1)
    else:
        raise SinewError(f"the bottom region's border could not be made a single loop in "
                         f"{_REGION_REPAIR_ROUNDS} rounds", obj=name, stage=STAGE)
    n_v = len(np.unique(f[region]))
    n_e = (3 * int(region.sum()) + len(border)) // 2
    if n_v - n_e + int(region.sum()) != 1:
        raise SinewError("the bottom region is not a disk (the surface has a handle there)",
                         obj=name, stage=STAGE)
    return region


def _ordered_loop(border, n_vertices):
    """Vertices of the single border loop in the direction the region's faces run it."""
    nxt = np.full(n_vertices, -1, dtype=np.int64)
    nxt[border[:, 0]] = border[:, 1]
    loop = [int(border[0, 0])]
    for _ in range(len(border) - 1):  # the loop is short (the region's rim), not the mesh
        loop.append(int(nxt[loop[-1]]))
    loop = np.asarray(loop)
    if nxt[loop[-1]] != loop[0] or len(np.unique(loop)) != len(border):
        raise SinewError("the bottom region's border is not a single loop", stage=STAGE)
    return loop


def generate_tendon(vertices, faces, *, foot_top_height, superior, theta_deg=THETA_DEG,
                    row_spacing=ROW_SPACING_MM, smooth_iterations=SMOOTH_ITERATIONS,
                    attachment_band=ATTACHMENT_BAND_MM, check_intersections=True, name=None):
    """Extrude the muscle's bottom down to ``foot_top_height``; returns ``(v, f, TendonResult)``.

    A muscle whose lowest point is already at or below the foot's top is returned unchanged
    (copies) with ``status="already_reaches"`` and ``gap_to_bone_mm`` <= 0, so a batch run over
    ``missing_tendon`` entries can go on. With ``check_intersections`` the result is tested for
    self-intersections (when the self-intersection stage is available) and a SinewError names
    the count if the new part crosses the surface.
    """
    v, f = as_surface(vertices, faces, name=name, stage=STAGE)
    s = _unit(superior)
    if not 0 < theta_deg < 90:
        raise SinewError(f"θ must be between 0 and 90 degrees, got {theta_deg}", obj=name, stage=STAGE)
    if not row_spacing > 0:
        raise SinewError(f"row spacing must be positive, got {row_spacing}", obj=name, stage=STAGE)
    topo = topology(f)
    if not (topo.closed and topo.oriented):
        raise SinewError("the muscle surface must be closed and oriented to grow a tendon "
                         f"({topo.boundary_edges} open, {topo.nonmanifold_edges} non-manifold, "
                         f"{topo.misoriented_edges} misoriented edges)", obj=name, stage=STAGE)
    height = v @ s
    drop = float(height.min() - foot_top_height)
    empty = np.zeros(0, dtype=np.int64)
    if drop <= 0:
        return v.copy(), f.copy(), TendonResult(
            status="already_reaches", tendon_vertices=empty, foot_attachment_vertices=empty,
            bottom_faces=empty, gap_faces=empty, rows=np.zeros((0, 0), dtype=np.int64),
            row_spacing_mm=0.0, row_spacing_min_mm=0.0, row_spacing_max_mm=0.0, row_step_max_mm=0.0,
            length_mm=0.0,
            moved_mm=0.0, gap_to_bone_mm=drop, region_faces_grown=0, region_faces_absorbed=0,
            theta_deg=float(theta_deg))

    region, grown, _ = bottom_region(v, f, s, theta_deg, name=name)
    adj = None
    for _ in range(_CROSSING_ROUNDS):
        out_v, out_f, rows, tendon, attach, smooth_record = _extrude(
            v, f, region, s, drop, foot_top_height, row_spacing, smooth_iterations, attachment_band, name)
        gap_faces = np.arange(len(f), len(out_f))
        if not check_intersections:
            break
        new_faces = np.concatenate([np.flatnonzero(region), gap_faces])
        crossing = _crossing_faces(out_v, out_f, new_faces)
        if crossing is None or len(crossing) == 0:
            break
        # where the region's border zigzags, faces of the rest hang below it and the straight
        # extrusion passes through them: they belong to the bottom, so they move with it
        if adj is None:
            adj = face_adjacency_matrix(f)
            shells = connected_components(adj, directed=False)[1]
            shell = np.isin(shells, shells[region])
        old = crossing[crossing < len(f)]
        hanging = old[shell[old] & ~region[old]]
        if len(hanging) == 0:
            raise SinewError("the generated tendon crosses itself or another shell of the surface; "
                             "check the muscle's bottom", obj=name, stage=STAGE)
        region[hanging] = True
        region = _as_disk(f, region, adj, theta_deg, name)
    else:
        raise SinewError(f"the generated tendon still crosses the muscle surface after "
                         f"{_CROSSING_ROUNDS} rounds of adding the faces it crosses to the bottom "
                         "region; try a smaller θ or check the muscle's bottom", obj=name, stage=STAGE)

    spacing = -np.diff(out_v[rows] @ s, axis=0).mean(axis=1)
    step = np.linalg.norm(np.diff(out_v[rows], axis=0), axis=2)
    return out_v, out_f, TendonResult(
        status="generated", tendon_vertices=np.sort(tendon), foot_attachment_vertices=attach,
        bottom_faces=np.flatnonzero(region), gap_faces=gap_faces, rows=rows,
        row_spacing_mm=float(spacing.mean()), row_spacing_min_mm=float(spacing.min()),
        row_spacing_max_mm=float(spacing.max()), row_step_max_mm=float(step.max()),
        length_mm=float(step.sum(axis=0).mean()), moved_mm=drop,
        gap_to_bone_mm=float((out_v @ s).min() - foot_top_height), region_faces_grown=grown,
        region_faces_absorbed=int(region.sum()) - grown, theta_deg=float(theta_deg), smooth=smooth_record)


def _extrude(v, f, region, s, drop, foot_top_height, row_spacing, smooth_iterations, attachment_band, name):
    """The paper's extrusion of ``region`` by ``drop`` along -s, gap rows, local smoothing."""
    loop = _ordered_loop(_region_border(f, region), len(v))
    n_loop = len(loop)
    interior = np.setdiff1d(np.unique(f[region]), loop)
    if np.isin(f[~region], interior).any():
        raise SinewError("the bottom region touches the rest of the muscle at a non-manifold vertex",
                         obj=name, stage=STAGE)
    n_seg = max(1, int(round(drop / row_spacing)))
    # rows 1..n_seg appended in order, row n_seg is the moved copy of the border
    rows = np.vstack([loop, len(v) + np.arange(n_seg * n_loop).reshape(n_seg, n_loop)])
    t = np.arange(1, n_seg + 1) / n_seg
    new_pos = v[loop][None, :, :] - (drop * t)[:, None, None] * s
    out_v = np.vstack([v, new_pos.reshape(-1, 3)])
    out_v[interior] -= drop * s
    out_f = f.copy()
    remap = np.arange(len(v))
    remap[loop] = rows[-1]
    out_f[region] = remap[f[region]]
    # the region's faces run its border a->b, so the rest runs b->a; the wall runs a->b on
    # each upper row and b->a on each lower row to pair with both
    up_a, up_b = rows[:-1], np.roll(rows[:-1], -1, axis=1)
    lo_a, lo_b = rows[1:], np.roll(rows[1:], -1, axis=1)
    gap = np.concatenate([np.stack([up_a, up_b, lo_b], -1).reshape(-1, 3),
                          np.stack([up_a, lo_b, lo_a], -1).reshape(-1, 3)])
    out_f = np.vstack([out_f, gap])

    tendon = np.concatenate([interior, rows[1:].ravel()])
    cap = np.concatenate([interior, rows[-1]])
    lowest = int(np.argmin(v @ s))
    ring = np.unique(out_f[(out_f == lowest).any(axis=1)])
    attach = np.union1d(cap[out_v[cap] @ s - foot_top_height <= attachment_band], ring)
    smooth_record = {}
    if smooth_iterations > 0:
        from .smooth import taubin_smooth
        heights = out_v[rows[1:]] @ s
        out_v, smoothed = taubin_smooth(out_v, out_f, iterations=smooth_iterations, subset=tendon,
                                        fixed=attach)
        # the rows keep their heights: smoothing rounds the wall across (and the cap fully), the
        # rows stay ``drop / n_seg`` apart along superior as built
        out_v[rows[1:]] += (heights - out_v[rows[1:]] @ s)[..., None] * s
        smooth_record = smoothed.as_dict()
    return out_v, out_f, rows, tendon, attach, smooth_record


def _crossing_faces(v, f, new_faces):
    """Faces in intersecting pairs that involve a new face (both members), or None when the
    self-intersection stage is not available. Only faces that can reach the new part are tested."""
    try:
        from .self_intersections import find_self_intersections
    except ImportError:
        return None
    corners = v[f[new_faces]].reshape(-1, 3)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    tri = v[f]
    near = np.flatnonzero(np.all(tri.min(axis=1) <= hi, axis=1) & np.all(tri.max(axis=1) >= lo, axis=1))
    pairs = near[np.asarray(find_self_intersections(v, f[near])).reshape(-1, 2)]
    return np.unique(pairs[np.isin(pairs, new_faces).any(axis=1)])
