"""Stage: generate a missing tendon by extruding a muscle's bottom towards the foot (paper 3.4).

As in the paper, the bottom region is grown from the faces around the muscle's lowest vertex
through adjacent faces whose normal is within θ of ``-superior`` (the angle to the transverse
plane), moved straight down (along ``-superior``) until the lowest point is level with the top
of the foot bone, and the gap to its original border is filled with rows of vertices every
``row_spacing`` mm, then Taubin-smoothed with the rest of the muscle fixed.

One change makes the result provably free of self-intersections: the grown region's border
zigzags up and down on real (noisy) surfaces, so faces of the rest hang below it and faces of
the region rise above it, right where the straight wall passes (the phantom soleus gave ~2000
crossing pairs that way). The muscle is therefore cut by the transverse plane through the top
of the grown region, and the part below that plane (containing the whole grown region) is what
moves. Then the rest lies above the plane, the wall between the plane and its moved copy, the
moved part below it, and the border is one planar loop (rows are planar, exactly 2 mm apart).

A second change departs from the paper on purpose: the tendon tapers. The paper's straight
extrusion makes a prism as wide as the muscle where it is cut, ~22 x 37 mm for the real medial
gastrocnemius (``vhf_lower_leg_l``), whereas an Achilles tendon is ~15 mm wide and ~6 mm thick.
There the soleus's and the medial head's tendons end ~5 mm apart, so the medial head's prism
swallowed most of the soleus's short tendon (748 of its 948 mm³, after the pipeline's smoothing),
and the overlap stage, which cuts the larger soleus first, split the soleus in two and left its
tendon and calcaneus attachment empty. So each row's cross-section is scaled (in the transverse
plane) about the loop's area centroid, linearly from 1 at the muscle to ``end_scale`` at the
moved loop, and the moved part is scaled by ``end_scale`` about the same point, transversely
only: heights do not change, so rows stay planar and 2 mm apart and the end still reaches the
foot's top. The moved part thus gets one affine map (a bijection), so it stays free of
self-intersections and inside its rim; the wall's rows are shrunk copies of a simple planar
loop, ~0.6 % apart from row to row. ``end_scale=1`` is the paper's extrusion, bit for bit.

The default 0.4 was measured on ``vhf_lower_leg_l`` (smoothed as in the pipeline): the ends are
then 15.7 x 6.1 mm (medial head, Achilles-sized), 8.7 x 3.8 (lateral head) and 2.3 x 2.0
(soleus, whose cut is near its pointed tip); the soleus/medial-head tendon overlap falls from
748 to 203 mm³ (of 478; from 282 to 30 mm³ in the bottom 20 mm) and after the overlap stage
every muscle is one piece with a non-empty tendon and calcaneus attachment. Already 0.9
avoids the split; 0.4 leaves margin and gives tendon-like proportions. What a taper about a fixed centre cannot
remove: the gastrocnemius tendons pass straight down through the side of the soleus's lower
belly (5200 and 1600 mm³ at 0.4, 8600 and 2600 at 1), which the overlap stage carves out as
grooves (the soleus stays one piece of genus 0).

Index contract: the first ``len(vertices)`` output vertices are the input vertices in the same
order (attachment indices stay valid); those below the cut move, all others are unchanged. The
points where the plane cuts edges (the border loop, on the original surface), the moved copy
of the loop and the gap rows are appended. Output faces start with the input faces in order
(a face the plane splits keeps one piece there; ``split_faces``), then the other pieces of the
split faces, then the gap faces.
"""

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError

from .errors import SinewError
from .mesh import as_surface, cross, edges_of, face_adjacency_matrix, face_normals, topology, unique_edges
from .parameters import BY_NAME
from .repair import RepairResult
from .self_intersections import find_self_intersections

STAGE = "tendon"
# the defaults are the parameter table's (core.parameters)
THETA_DEG = BY_NAME["tendon_theta"].default
ROW_SPACING_MM = BY_NAME["tendon_row_spacing"].default
#: the taper stops here: the muscle tet sizing (facets up to 5 mm) must resolve it
MIN_END_WIDTH_MM = BY_NAME["tendon_min_end_width"].default
#: Taubin iterations on the new part only (the rest of the muscle stays fixed)
SMOOTH_ITERATIONS = BY_NAME["tendon_smooth_iterations"].default
#: moved vertices this close (mm, along superior) to the foot's top form the foot attachment (the
#: 2 mm the real manifests use for proximity attachments), plus the lowest vertex's neighbours
#: so that a pointed bottom still gives a patch, not a single vertex
ATTACHMENT_BAND_MM = 2.0
#: transverse scale of the tendon's end relative to the muscle's cut; see the module docstring
END_SCALE = BY_NAME["tendon_end_scale"].default
#: the cut plane goes through the widest gap between vertex heights this far below its target,
#: so that no vertex lies on it and the split pieces are not needlessly thin
_CUT_WINDOW_MM = 1.0


@dataclass
class TendonResult:
    status: str  # "generated" | "already_reaches"
    tendon_vertices: np.ndarray  # moved vertices + moved loop + gap rows (output indices)
    foot_attachment_vertices: np.ndarray  # moved vertices within ATTACHMENT_BAND_MM of the foot top
    bottom_faces: np.ndarray  # the moved part's faces (output indices)
    gap_faces: np.ndarray  # the wall's faces (appended last)
    split_faces: np.ndarray  # input faces the cut plane split (their first piece stays there)
    rows: np.ndarray  # (n_rows, loop) vertex indices, row 0 = the loop on the muscle
    row_spacing_mm: float  # measured mean distance between consecutive rows along superior
    row_spacing_min_mm: float
    row_spacing_max_mm: float
    row_step_max_mm: float  # largest 3-D distance between corresponding vertices of two rows
    length_mm: float  # mean length of the wall from the muscle's border to the cap
    moved_mm: float  # how far the bottom moved along -superior
    gap_to_bone_mm: float  # lowest point minus foot top, along superior (0 = touching)
    cut_height_mm: float  # height of the cut plane along superior
    region_faces_grown: int  # the paper's bottom region (θ growth), all below the cut
    islands_absorbed: int  # faces above the cut enclosed by the moved part (a dimple)
    theta_deg: float
    end_scale: float  # transverse scale of the last row and the cap (1 = the paper's prism)
    end_width_mm: float  # largest extent of the last row across (transverse plane)
    smooth: dict = field(default_factory=dict)

    @property
    def tendon_faces(self) -> np.ndarray:
        return np.concatenate([self.bottom_faces, self.gap_faces])

    def as_dict(self) -> dict[str, object]:
        return {
            "status": self.status,
            "tendon_vertices": int(len(self.tendon_vertices)),
            "foot_attachment_vertices": int(len(self.foot_attachment_vertices)),
            "bottom_faces": int(len(self.bottom_faces)),
            "gap_faces": int(len(self.gap_faces)),
            "split_faces": int(len(self.split_faces)),
            "rows": int(len(self.rows)),
            "loop_vertices": int(self.rows.shape[1]) if self.rows.size else 0,
            "row_spacing_mm": self.row_spacing_mm,
            "row_spacing_min_mm": self.row_spacing_min_mm,
            "row_spacing_max_mm": self.row_spacing_max_mm,
            "row_step_max_mm": self.row_step_max_mm,
            "length_mm": self.length_mm,
            "moved_mm": self.moved_mm,
            "gap_to_bone_mm": self.gap_to_bone_mm,
            "cut_height_mm": self.cut_height_mm,
            "region_faces_grown": self.region_faces_grown,
            "islands_absorbed": self.islands_absorbed,
            "theta_deg": self.theta_deg,
            "end_scale": self.end_scale,
            "end_width_mm": self.end_width_mm,
            "smooth": self.smooth,
        }


def _unit(superior):
    s = np.asarray(superior, dtype=np.float64).reshape(-1)
    norm = np.linalg.norm(s) if s.shape == (3,) else 0.0
    if not np.isfinite(norm) or norm == 0:
        raise SinewError(f"superior must be a non-zero 3-vector, got {superior!r}", stage=STAGE)
    return s / norm


def foot_top(vertices: np.ndarray, superior: np.ndarray) -> float:
    """Height of the foot bone's top: the largest projection of its vertices on ``superior``."""
    return float((np.asarray(vertices, dtype=np.float64) @ _unit(superior)).max())


def superior_from_tibia(vertices: np.ndarray) -> np.ndarray:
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


def bottom_region(
    vertices: np.ndarray, faces: np.ndarray, superior: np.ndarray, theta_deg: float = THETA_DEG
) -> np.ndarray:
    """The paper's F_bottom as a boolean face mask: faces around the lowest vertex, grown through
    adjacent faces whose normal is within ``theta_deg`` of ``-superior``."""
    v, f = vertices, faces
    s = _unit(superior)
    seeds = (f == int(np.argmin(v @ s))).any(axis=1)
    inside = seeds | (face_normals(v, f) @ -s > np.cos(np.radians(theta_deg)))
    idx = np.flatnonzero(inside)
    _, labels = connected_components(face_adjacency_matrix(f)[idx][:, idx], directed=False)
    region = np.zeros(len(f), dtype=bool)
    region[idx[np.isin(labels, labels[seeds[idx]])]] = True
    return region


def _cut_height(height, target):
    """A plane height just below ``target`` in the widest gap between vertex heights."""
    lo = max(target - _CUT_WINDOW_MM, height.min())
    levels = np.unique(np.concatenate([[lo, target], height[(height > lo) & (height < target)]]))
    gaps = np.diff(levels)
    k = int(np.argmax(gaps))
    return float(levels[k] + 0.5 * gaps[k])


def _split(v, f, height, cut):
    """Split the faces the plane ``height == cut`` crosses (no vertex lies on it).

    Returns (vertices with the edge points appended, faces, below mask per face, split face
    indices). A split face keeps its lone-side piece at its index; the two others are appended.
    """
    below = height < cut
    n_below = below[f].sum(axis=1)
    split = np.flatnonzero((n_below == 1) | (n_below == 2))
    fs = f[split]
    lone_below = n_below[split] == 1
    lone = np.argmax(below[fs] == lone_below[:, None], axis=1)
    turn = (lone[:, None] + np.arange(3)) % 3  # rotate each face so its lone vertex comes first
    a, b, c = np.take_along_axis(fs, turn, axis=1).T
    crossing = np.sort(np.concatenate([np.stack([a, b], 1), np.stack([c, a], 1)]), axis=1)
    edges, inv = np.unique(crossing, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    t = (cut - height[edges[:, 0]]) / (height[edges[:, 1]] - height[edges[:, 0]])
    points = v[edges[:, 0]] + t[:, None] * (v[edges[:, 1]] - v[edges[:, 0]])
    p = len(v) + inv[: len(split)]  # on edge a-b
    q = len(v) + inv[len(split) :]  # on edge c-a
    out_f = f.copy()
    out_f[split] = np.stack([a, p, q], 1)
    out_f = np.vstack([out_f, np.stack([p, b, c], 1), np.stack([p, c, q], 1)])
    out_below = np.concatenate([n_below == 3, ~lone_below, ~lone_below])
    out_below[split] = lone_below
    return np.vstack([v, points]), out_f, out_below, split


def _loop(border):
    """Vertices of one border loop (directed half-edges) in order, or None if not one loop."""
    nxt = dict(zip(border[:, 0].tolist(), border[:, 1].tolist()))
    if len(nxt) != len(border):
        return None
    loop = [int(border[0, 0])]
    for _ in range(len(border) - 1):  # the loop is the cut's contour, not the mesh
        loop.append(nxt[loop[-1]])
    if nxt[loop[-1]] != loop[0] or len(set(loop)) != len(border):
        return None
    return np.asarray(loop)


def _moving_part(f, below, lowest, adj):
    """The faces below the cut connected to the lowest vertex, plus what they enclose (every
    other piece of its shell but the largest). Returns (mask, islands) or None if not a disk."""
    idx = np.flatnonzero(below)
    _, labels = connected_components(adj[idx][:, idx], directed=False)
    seeds = (f[idx] == lowest).any(axis=1)
    part = np.zeros(len(f), dtype=bool)
    part[idx[np.isin(labels, labels[seeds])]] = True
    _, shells = connected_components(adj, directed=False)
    rest = np.flatnonzero(np.isin(shells, shells[part]) & ~part)
    if len(rest) == 0:
        return None
    n_parts, pieces = connected_components(adj[rest][:, rest], directed=False)
    islands = rest[pieces != np.argmax(np.bincount(pieces))] if n_parts > 1 else rest[:0]
    part[islands] = True
    he = edges_of(f[part])
    _, inv = unique_edges(f[part])
    border = he[np.bincount(inv)[inv] == 1]
    n_faces = int(part.sum())
    if len(np.unique(f[part])) - (3 * n_faces + len(border)) // 2 + n_faces != 1:
        return None  # a handle, or more than one border loop: not a disk
    return part, len(islands), border


def generate_tendon(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    foot_top_height: float,
    superior: np.ndarray,
    theta_deg: float = THETA_DEG,
    row_spacing: float = ROW_SPACING_MM,
    end_scale: float = END_SCALE,
    min_end_width: float = MIN_END_WIDTH_MM,
    smooth_iterations: int = SMOOTH_ITERATIONS,
    attachment_band: float = ATTACHMENT_BAND_MM,
    check_intersections: bool = True,
    name: str | None = None,
) -> tuple[np.ndarray, np.ndarray, TendonResult]:
    """Extrude the muscle's bottom down to ``foot_top_height``; returns ``(v, f, TendonResult)``.

    A muscle whose lowest point is already at or below the foot's top is returned unchanged
    (copies) with ``status="already_reaches"`` and ``gap_to_bone_mm`` <= 0, so a batch run over
    ``missing_tendon`` entries can go on. If the part below the cut through the top of the grown
    region is not a disk (the plane passes a fork of the muscle), lower cuts are tried (the
    region border's median and lowest heights) before a SinewError. With
    ``check_intersections`` the new part is tested against the whole surface (it can only fail
    where another lobe of the muscle hangs below the cut) and a crossing is a SinewError.
    ``end_scale`` in (0, 1] tapers the tendon (see the module docstring), but never below
    ``min_end_width`` mm across; 1 is the paper's straight extrusion.
    """
    v, f = as_surface(vertices, faces, name=name, stage=STAGE)
    s = _unit(superior)
    if not 0 < theta_deg < 90:
        raise SinewError(f"θ must be between 0 and 90 degrees, got {theta_deg}", obj=name, stage=STAGE)
    if not row_spacing > 0:
        raise SinewError(f"row spacing must be positive, got {row_spacing}", obj=name, stage=STAGE)
    if not 0 < end_scale <= 1:
        raise SinewError(f"the tendon's end scale must be in (0, 1], got {end_scale}", obj=name, stage=STAGE)
    topo = topology(f)
    if not (topo.closed and topo.oriented):
        raise SinewError(
            "the muscle surface must be closed and oriented to grow a tendon "
            f"({topo.boundary_edges} open, {topo.nonmanifold_edges} non-manifold, "
            f"{topo.misoriented_edges} misoriented edges)",
            obj=name,
            stage=STAGE,
        )
    height = v @ s
    lowest = int(np.argmin(height))
    drop = float(height[lowest] - foot_top_height)
    empty = np.zeros(0, dtype=np.int64)
    if drop <= 0:
        return (
            v.copy(),
            f.copy(),
            TendonResult(
                status="already_reaches",
                tendon_vertices=empty,
                foot_attachment_vertices=empty,
                bottom_faces=empty,
                gap_faces=empty,
                split_faces=empty,
                rows=np.zeros((0, 0), dtype=np.int64),
                row_spacing_mm=0.0,
                row_spacing_min_mm=0.0,
                row_spacing_max_mm=0.0,
                row_step_max_mm=0.0,
                length_mm=0.0,
                moved_mm=0.0,
                gap_to_bone_mm=drop,
                cut_height_mm=float(height[lowest]),
                region_faces_grown=0,
                islands_absorbed=0,
                theta_deg=float(theta_deg),
                end_scale=float(end_scale),
                end_width_mm=0.0,
            ),
        )

    region = bottom_region(v, f, s, theta_deg)
    rim = height[np.unique(f[region])]
    for target in dict.fromkeys([rim.max(), float(np.median(rim)), rim.min()]):
        if target <= height[lowest]:
            continue
        cut = _cut_height(height, target)
        cv, cf, below, split = _split(v, f, height, cut)
        found = _moving_part(cf, below, lowest, face_adjacency_matrix(cf))
        if found is not None and (loop := _loop(found[2])) is not None:
            break
    else:
        raise SinewError(
            "the muscle's bottom is not a disk below any cut through its bottom region "
            "(a fork or a handle there); cannot extrude one tendon",
            obj=name,
            stage=STAGE,
        )
    part, islands, _ = found

    n_loop, n_seg = len(loop), max(1, int(round(drop / row_spacing)))
    # rows 1..n_seg appended in order, row n_seg is the moved copy of the loop
    rows = np.vstack([loop, len(cv) + np.arange(n_seg * n_loop).reshape(n_seg, n_loop)])
    t = np.arange(1, n_seg + 1) / n_seg
    centre = _centroid(cv[loop], s)
    across = _transverse(cv[loop] - centre, s)
    # never narrower than min_end_width: a thinner tendon holds no tet nodes at the muscle sizing,
    # and its attachment to the foot would be empty in the FE model
    end_scale = float(min(1.0, max(end_scale, min_end_width / max(_width(across), 1e-9))))
    shrink = (1 - end_scale) * t  # the taper: row k is scaled by 1 - shrink[k] about the centre
    out_v = np.vstack(
        [cv, (cv[loop][None] - (drop * t)[:, None, None] * s - shrink[:, None, None] * across[None]).reshape(-1, 3)]
    )
    moved = np.setdiff1d(np.unique(cf[part]), loop)
    # the moved part gets the last row's transform, an affine bijection: it stays free of
    # self-intersections and below the last row's plane
    out_v[moved] -= drop * s + (1 - end_scale) * _transverse(cv[moved] - centre, s)
    remap = np.arange(len(cv))
    remap[loop] = rows[-1]
    out_f = cf.copy()
    out_f[part] = remap[cf[part]]
    # the moving part runs the loop a->b, the rest b->a; the wall runs a->b on each upper row
    # and b->a on each lower row to pair with both
    up_a, up_b = rows[:-1], np.roll(rows[:-1], -1, axis=1)
    lo_a, lo_b = rows[1:], np.roll(rows[1:], -1, axis=1)
    gap = np.concatenate(
        [np.stack([up_a, up_b, lo_b], -1).reshape(-1, 3), np.stack([up_a, lo_b, lo_a], -1).reshape(-1, 3)]
    )
    gap_faces = len(out_f) + np.arange(len(gap))
    out_f = np.vstack([out_f, gap])

    tendon = np.concatenate([moved, rows[1:].ravel()])
    cap = np.concatenate([moved, rows[-1]])
    ring = np.unique(out_f[(out_f == lowest).any(axis=1)])
    attach = np.union1d(cap[out_v[cap] @ s - foot_top_height <= attachment_band], ring)
    smooth_record = {}
    if smooth_iterations > 0:
        from .smooth import taubin_smooth

        fixed_height = out_v[tendon] @ s
        out_v, smoothed = taubin_smooth(out_v, out_f, iterations=smooth_iterations, subset=tendon, fixed=attach)
        smooth_record = smoothed.as_dict()
        # smoothing rounds the wall across and the cap, but nothing crosses the planes: rows keep
        # their heights (planar, ``drop / n_seg`` apart) and what was below the cut stays below
        # the moved loop
        new_height = out_v[tendon] @ s
        was_below = (cv[moved] @ s) < cut  # not the islands: they were above the cut
        target = fixed_height.copy()
        target[: len(moved)] = np.where(
            was_below, np.minimum(new_height[: len(moved)], cut - drop), new_height[: len(moved)]
        )
        out_v[tendon] += (target - new_height)[:, None] * s

    if check_intersections:
        crossing = _crossings(out_v, out_f, np.concatenate([np.flatnonzero(part), gap_faces]))
        if crossing:
            raise SinewError(
                f"the generated tendon crosses the muscle surface ({crossing} intersecting "
                "triangle pairs): part of the muscle hangs below the cut; check its bottom",
                obj=name,
                stage=STAGE,
            )
    spacing = -np.diff(out_v[rows] @ s, axis=0).mean(axis=1)
    step = np.linalg.norm(np.diff(out_v[rows], axis=0), axis=2)
    end_width = _width(_transverse(out_v[rows[-1]] - centre, s))
    return (
        out_v,
        out_f,
        TendonResult(
            status="generated",
            tendon_vertices=np.sort(tendon),
            foot_attachment_vertices=attach,
            bottom_faces=np.flatnonzero(part),
            gap_faces=gap_faces,
            split_faces=split,
            rows=rows,
            row_spacing_mm=float(spacing.mean()),
            row_spacing_min_mm=float(spacing.min()),
            row_spacing_max_mm=float(spacing.max()),
            row_step_max_mm=float(step.max()),
            length_mm=float(step.sum(axis=0).mean()),
            moved_mm=drop,
            gap_to_bone_mm=float((out_v @ s).min() - foot_top_height),
            cut_height_mm=cut,
            region_faces_grown=int(region.sum()),
            islands_absorbed=islands,
            theta_deg=float(theta_deg),
            end_scale=float(end_scale),
            end_width_mm=end_width,
            smooth=smooth_record,
        ),
    )


def repair_and_generate_tendon(
    vertices: np.ndarray, faces: np.ndarray, repair_options: dict | None = None, **options: object
) -> tuple[np.ndarray, np.ndarray, TendonResult, RepairResult | None]:
    """:func:`generate_tendon` on a muscle that is first repaired where it is open or non-manifold
    (a segmentation cut by the scan), with :func:`core.repair.repair_surface` and
    ``repair_options`` (None: never). Returns ``(v, f, TendonResult, RepairResult or None)``; the
    repair's cuts (``RepairResult.cuts``) carry the cut caps' rims."""
    repaired = None
    if repair_options is not None:
        topo = topology(np.asarray(faces, dtype=np.int64))
        if not (topo.closed and topo.oriented):
            from .repair import repair_surface

            vertices, faces, repaired, _ = repair_surface(vertices, faces, **repair_options)
    v, f, result = generate_tendon(vertices, faces, **options)
    return v, f, result, repaired


def _transverse(d, s):
    """The components of the vectors ``d`` across ``s`` (in the transverse plane)."""
    return d - np.outer(d @ s, s)


def _centroid(loop, s):
    """Area centroid of a planar loop whose plane is normal to ``s`` (a triangle fan from the
    vertex mean, so unevenly spaced loop vertices do not pull it aside)."""
    o = loop.mean(axis=0)
    a, b = loop - o, np.roll(loop, -1, axis=0) - o
    area = cross(a, b) @ s
    if abs(area.sum()) <= 1e-12 * max(np.abs(area).sum(), 1e-300):
        return o
    return o + (area @ (a + b)) / (3 * area.sum())


def _width(points):
    """Largest distance between two of ``points`` (the diameter, over their convex hull)."""
    if len(points) > 16:
        try:
            # 2-D hull in the points' own plane; the diameter lies between hull vertices
            c = points - points.mean(axis=0)
            basis = np.linalg.svd(c, full_matrices=False)[2][:2]
            points = points[ConvexHull(c @ basis.T).vertices]
        except QhullError:
            pass
    return float(np.sqrt(((points[:, None] - points[None]) ** 2).sum(axis=2).max()))


def _crossings(v, f, new_faces):
    """Intersecting pairs that involve a new face. Only faces that can reach the new part are
    handed to the detector."""
    corners = v[f[new_faces]].reshape(-1, 3)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    tri = v[f]
    near = np.flatnonzero(np.all(tri.min(axis=1) <= hi, axis=1) & np.all(tri.max(axis=1) >= lo, axis=1))
    pairs = near[np.asarray(find_self_intersections(v, f[near])).reshape(-1, 2)]
    return int(np.isin(pairs, new_faces).any(axis=1).sum())
