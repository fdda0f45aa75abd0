"""Smoothing keeps every object's volume while still removing the staircase of thick slices.

Scan-like inputs are made here from the real surfaces: voxelised at 1 x 1 x 4 mm (one label per
voxel, the centre's inside/outside) and extracted as the 0.5 level set of the labels, as
marching cubes extracts it from a label image (over Kuhn's tetrahedra, which makes it closed and
manifold without marching cubes' ambiguous cases). The original surface is the known answer.
"""

import numpy as np
import pymeshlab
import pytest
import trimesh
from conftest import DATA, real_surface
from scipy.spatial import cKDTree

from core.errors import SinewError
from core.mesh import face_normals, signed_volume, topology
from core.smooth import taubin_smooth

SCAN_SPACING = (1.0, 1.0, 4.0)


def voxelise(vertices, faces, spacing=SCAN_SPACING):
    """Labels (nx, ny, nz) of the voxel centres inside a closed surface, by the parity of the
    surface's crossings along z below each centre; and the centre of voxel (0, 0, 0)."""
    v, f, h = np.asarray(vertices, float), np.asarray(faces), np.asarray(spacing, float)
    # an origin off round values, so that no ray runs exactly through a vertex or an edge
    origin = v.min(axis=0) - 2 * h + np.array([0.1234567, 0.2345678, 0.3456789]) * h
    shape = np.ceil((v.max(axis=0) - origin) / h).astype(int) + 3
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    lo = np.ceil((np.minimum(np.minimum(a, b), c)[:, :2] - origin[:2]) / h[:2]).astype(int)
    hi = np.floor((np.maximum(np.maximum(a, b), c)[:, :2] - origin[:2]) / h[:2]).astype(int)
    ni, nj = np.maximum(hi - lo + 1, 0).T
    count = ni * nj  # the columns under each triangle's bounding box
    tri = np.repeat(np.arange(len(f)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    i = lo[tri, 0] + local // np.maximum(nj[tri], 1)
    j = lo[tri, 1] + local % np.maximum(nj[tri], 1)
    px, py = origin[0] + i * h[0], origin[1] + j * h[1]
    A, B, C = a[tri], b[tri], c[tri]
    det = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (B[:, 1] - A[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        wb = ((px - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (py - A[:, 1])) / det
        wc = ((B[:, 0] - A[:, 0]) * (py - A[:, 1]) - (px - A[:, 0]) * (B[:, 1] - A[:, 1])) / det
    wa = 1 - wb - wc
    hit = (det != 0) & (wa >= 0) & (wb >= 0) & (wc >= 0)
    z = wa * A[:, 2] + wb * B[:, 2] + wc * C[:, 2]
    # a crossing at height z flips inside/outside for every voxel centre above it
    k = np.ceil((z[hit] - origin[2]) / h[2]).astype(int)
    flips = np.zeros(tuple(shape), dtype=np.int64)
    np.add.at(flips, (i[hit], j[hit], k), 1)
    return (np.cumsum(flips, axis=2) % 2).astype(bool), origin


# Kuhn's six tetrahedra of a cube around its diagonal 0-7 (corner bits x=1, y=2, z=4): the same in
# every cube, so neighbouring cubes share their face diagonals
KUHN = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))


def label_surface(labels, origin, spacing=SCAN_SPACING):
    """The 0.5 level set of 0/1 labels at voxel centres: vertices at the midpoints of grid edges
    between an inside and an outside centre, faces oriented outwards."""
    lab = np.pad(np.asarray(labels, bool), 1)
    h, org = np.asarray(spacing, float), np.asarray(origin, float) - np.asarray(spacing, float)
    strides = np.array([lab.shape[1] * lab.shape[2], lab.shape[2], 1])
    flat = lab.ravel()
    cubes = np.stack(np.meshgrid(*[np.arange(s - 1) for s in lab.shape], indexing="ij"), -1).reshape(-1, 3)
    corner = np.array(
        [(c & 1) * strides[0] + ((c >> 1) & 1) * strides[1] + ((c >> 2) & 1) * strides[2] for c in range(8)]
    )
    base = cubes @ strides
    values = flat[base[:, None] + corner]
    mixed = values.any(axis=1) & ~values.all(axis=1)
    base, values = base[mixed], values[mixed]
    others = np.array([[o for o in range(4) if o != k] for k in range(4)])
    cut = []  # (triangles, 3, 2): each corner of a triangle on the grid edge (inside, outside)
    for tet in KUHN:
        ids, val = base[:, None] + corner[list(tet)], values[:, list(tet)]
        inside = val.sum(axis=1)
        for lone_inside, n in ((True, 1), (False, 3)):  # one corner alone on its side
            sel = inside == n
            lone = np.argmax(val[sel] == lone_inside, axis=1)
            p = ids[sel][np.arange(sel.sum()), lone]
            q = np.take_along_axis(ids[sel], others[lone], axis=1)
            edges = np.stack([np.repeat(p[:, None], 3, axis=1), q], axis=-1)
            cut.append(edges if lone_inside else edges[..., ::-1])
        sel = inside == 2  # a quad between the two inside corners a, b and the outside c, d
        a, b, c, d = np.take_along_axis(ids[sel], np.argsort(~val[sel], axis=1, kind="stable"), axis=1).T
        ac, ad, bd, bc = (np.stack(e, axis=-1) for e in ((a, c), (a, d), (b, d), (b, c)))
        cut += [np.stack([ac, ad, bd], axis=1), np.stack([ac, bd, bc], axis=1)]
    edges = np.concatenate(cut)
    keys, faces = np.unique(edges[..., 0] * flat.size + edges[..., 1], return_inverse=True)
    faces = faces.reshape(-1, 3)

    def at(point):
        return org + np.stack(np.unravel_index(point, lab.shape), axis=-1) * h

    vertices = 0.5 * (at(keys // flat.size) + at(keys % flat.size))
    tri = vertices[faces]
    outward = at(edges[:, 0, 1]) - at(edges[:, 0, 0])
    flip = np.einsum("ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), outward) < 0
    faces[flip] = faces[flip][:, ::-1]
    return vertices, faces


def scan_like(vertices, faces, spacing=SCAN_SPACING):
    return label_surface(*voxelise(vertices, faces, spacing), spacing)


def closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, row by row (Ericson, Real-Time Collision
    Detection, 5.1.5)."""

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    ab, ac = b - a, c - a
    d1, d2 = dot(ab, p - a), dot(ac, p - a)
    d3, d4 = dot(ab, p - b), dot(ac, p - b)
    d5, d6 = dot(ab, p - c), dot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    out, done = np.empty_like(p), np.zeros(len(p), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        regions = [
            ((d1 <= 0) & (d2 <= 0), a),
            ((d3 >= 0) & (d4 <= d3), b),
            ((d6 >= 0) & (d5 <= d6), c),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + (d1 / (d1 - d3))[:, None] * ab),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + (d2 / (d2 - d6))[:, None] * ac),
            ((va <= 0) & (d4 >= d3) & (d5 >= d6), b + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None] * (c - b)),
            (np.ones(len(p), bool), a + (vb * denom)[:, None] * ab + (vc * denom)[:, None] * ac),
        ]
        for mask, point in regions:
            m = mask & ~done
            out[m] = point[m]
            done |= m
    return out


def distance_to_surface(points, vertices, faces, candidates=24):
    """Distance of each point to a fine triangle surface: exact over the triangles whose centroids
    are nearest (the surfaces' triangles are small next to the distances measured)."""
    v, f = np.asarray(vertices, float), np.asarray(faces)
    _, near = cKDTree(v[f].mean(axis=1)).query(points, k=candidates)
    p, t = np.repeat(points, candidates, axis=0), near.ravel()
    q = closest_on_triangles(p, v[f[t, 0]], v[f[t, 1]], v[f[t, 2]])
    return np.linalg.norm(q - p, axis=1).reshape(-1, candidates).min(axis=1)


def staircase_area_percent(vertices, faces, degrees=10.0):
    """Share of the area whose normal lies within ``degrees`` of the slice axis: the treads of a
    staircase of slices along z."""
    n = face_normals(vertices, faces, unit=False)
    area = np.linalg.norm(n, axis=1)
    tread = np.abs(n[:, 2]) > np.cos(np.radians(degrees)) * area
    return 100.0 * area[tread].sum() / area.sum()


def volume_change(before, after, faces):
    return abs(signed_volume(after, faces) / signed_volume(before, faces) - 1)


def decimated(name, faces):
    v, f = real_surface(name)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=faces, preservenormal=True, preservetopology=True)
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


@pytest.fixture(scope="module")
def scans():
    out = {}
    for name in ("tibialis_anterior_l", "plantaris_l", "ligament_lcl_l"):
        v, f = real_surface(name)
        out[name] = (v, f, *scan_like(v, f))
    return out


# --- the scan-like fixture itself --------------------------------------------------------------


def test_scan_like_surface_is_closed_manifold_and_near_the_original(scans):
    v, f, sv, sf = scans["tibialis_anterior_l"]
    t = topology(sf)
    assert (t.boundary_edges, t.nonmanifold_edges, t.misoriented_edges, t.components) == (0, 0, 0, 1)
    mesh = trimesh.Trimesh(sv, sf, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert volume_change(v, v, f) == 0 and abs(mesh.volume / signed_volume(v, f) - 1) < 0.01
    # every vertex within a voxel's half diagonal of the original; the treads are there
    d = distance_to_surface(sv, v, f)
    assert d.max() < 0.5 * np.linalg.norm(SCAN_SPACING)
    assert staircase_area_percent(sv, sf) > 5 * staircase_area_percent(v, f) + 5


def test_distance_agrees_with_pymeshlab_hausdorff(scans):
    v, f, sv, sf = scans["plantaris_l"]
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(sv, sf))
    ms.add_mesh(pymeshlab.Mesh(v, f))
    theirs = ms.get_hausdorff_distance(
        sampledmesh=0, targetmesh=1, samplevert=True, sampleedge=False, sampleface=False, samplenum=len(sv)
    )
    ours = distance_to_surface(sv, v, f)
    assert ours.mean() == pytest.approx(theirs["mean"], rel=0.02)
    assert ours.max() == pytest.approx(theirs["max"], rel=0.02)


# --- volume --------------------------------------------------------------------------------------

#: the surfaces plain Taubin shrinks most (-48 % to -2 %), a cartilage sheet and three fine ones
REPRESENTATIVE = (
    "ligament_lcl_l",
    "gemellus_inferior_l",
    "gemellus_superior_l",
    "extensor_hallucis_longus_l",
    "cartilage_tibia_distal_l",
    "plantaris_l",
    "ligament_mcl_l",
    "coccyx",
    "popliteus_l",
    "cartilage_talus_l",
    "intermediate_cuneiform_l",
    "soleus_l",
    "tibia_l",
)


@pytest.mark.parametrize("name", REPRESENTATIVE)
def test_real_surfaces_keep_their_volume(name):
    v, f = real_surface(name)
    out, result = taubin_smooth(v, f)
    assert volume_change(v, out, f) < 1e-6
    assert result.keep_volume and result.warning is None
    assert result.volume_change_percent == pytest.approx(100 * (signed_volume(out, f) / signed_volume(v, f) - 1))
    assert np.linalg.norm(out - v, axis=1).max() < 5.0  # vertex order kept
    assert result.restore_max_mm < 2.0


@pytest.mark.slow
def test_all_real_surfaces_keep_their_volume_within_one_percent():
    names = sorted(p.stem for p in DATA.glob("*.ply"))
    assert len(names) == 63
    worst = max(volume_change(v, taubin_smooth(v, f)[0], f) for v, f in map(real_surface, names))
    assert worst < 0.01


@pytest.mark.parametrize("name", ["tibialis_anterior_l", "plantaris_l", "ligament_lcl_l", "patella_l"])
def test_coarse_versions_keep_their_volume_and_come_closer_to_the_original(name):
    """Decimated to ~300 vertices plain Taubin loses 13-71 %; kept, the surface is nearer the
    original fine surface than plain Taubin's, both ways."""
    v, f = real_surface(name)
    cv, cf = decimated(name, 600)
    plain, r_plain = taubin_smooth(cv, cf, keep_volume=False)
    kept, _ = taubin_smooth(cv, cf)
    assert r_plain.volume_change_percent < -10
    assert volume_change(cv, kept, cf) < 0.01

    def mean_distance(x):
        return 0.5 * (distance_to_surface(x, v, f).mean() + distance_to_surface(v, x, cf, candidates=16).mean())

    assert mean_distance(kept) < 0.9 * mean_distance(plain)


def test_small_sphere_keeps_its_volume():
    s = trimesh.creation.icosphere(subdivisions=2, radius=2.0)  # 162 vertices, plain Taubin: -41 %
    out, result = taubin_smooth(s.vertices, s.faces)
    assert result.taubin_volume_change_percent < -30
    assert volume_change(s.vertices, out, s.faces) < 1e-6
    radius = np.linalg.norm(out - out.mean(axis=0), axis=1)
    assert radius.std() < 0.05 * radius.mean()  # still a sphere, not a re-inflated blob


def test_open_surface_keeps_the_volume_of_its_cones():
    """A muscle cut open by a field of view: no enclosed volume, but smoothing still works and
    keeps the volume of the cones from its centroid (as close holes would see it)."""
    v, f = real_surface("plantaris_l")
    f = f[v[f].mean(axis=1)[:, 2] < np.median(v[:, 2])]
    assert topology(f).boundary_edges > 0
    out, _ = taubin_smooth(v, f)
    apex = v[f].mean(axis=(0, 1))

    def cones(x):
        a, b, c = (x[f[:, k]] - apex for k in range(3))
        return np.einsum("ij,ij->", a, np.cross(b, c)) / 6

    assert abs(cones(out) / cones(v) - 1) < 1e-6


# --- the staircase -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["tibialis_anterior_l", "plantaris_l", "ligament_lcl_l"])
def test_scan_staircase_is_removed_and_the_volume_kept(scans, name):
    v, f, sv, sf = scans[name]
    plain, _ = taubin_smooth(sv, sf, keep_volume=False)
    kept, _ = taubin_smooth(sv, sf)
    assert volume_change(sv, kept, sf) < 0.01
    before, after, after_plain = (distance_to_surface(x, v, f) for x in (sv, kept, plain))
    # nearer the original: mean and 95th percentile at least 35 % down, as much as plain Taubin
    for stat in (np.mean, lambda d: np.percentile(d, 95)):
        assert stat(after) < 0.65 * stat(before)
        assert stat(after) < 1.02 * stat(after_plain)
    # the treads are gone as with plain Taubin
    treads = staircase_area_percent(kept, sf)
    assert treads < 0.2 * staircase_area_percent(sv, sf)
    assert treads < staircase_area_percent(plain, sf) + 0.5


# --- plain Taubin, fixed and subset, failures ------------------------------------------------------


def test_plain_taubin_is_trimesh_filter_taubin():
    """keep_volume=False is the paper's plain Taubin, as trimesh computes it (single steps, so 2N)."""
    v, f = real_surface("gemellus_inferior_l")
    out, result = taubin_smooth(v, f, keep_volume=False)
    mesh = trimesh.Trimesh(v.copy(), f, process=False)
    trimesh.smoothing.filter_taubin(mesh, lamb=0.33, nu=0.331, iterations=2000)
    assert np.abs(out - mesh.vertices).max() < 1e-8
    assert not result.keep_volume and result.restore_max_mm == 0
    assert result.volume_change_percent == result.taubin_volume_change_percent < -20


def test_fixed_and_subset_stay_put_while_the_rest_keeps_the_volume():
    v, f = real_surface("plantaris_l")
    fixed = np.arange(0, len(v), 5)
    out, _ = taubin_smooth(v, f, fixed=fixed)
    assert np.array_equal(out[fixed], v[fixed]) and volume_change(v, out, f) < 1e-6
    subset = np.flatnonzero(v[:, 2] < np.median(v[:, 2]))
    out, _ = taubin_smooth(v, f, subset=subset)
    others = np.setdiff1d(np.arange(len(v)), subset)
    assert np.array_equal(out[others], v[others]) and volume_change(v, out, f) < 1e-6


def test_a_tiny_object_collapsing_is_a_named_failure():
    s = trimesh.creation.icosphere(subdivisions=1, radius=2.0)  # 42 vertices: 1000 iterations leave 0.01 %
    for keep in (True, False):
        with pytest.raises(SinewError, match="collapsed.*smooth_iterations") as err:
            taubin_smooth(s.vertices, s.faces, keep_volume=keep, name="speck")
        assert str(err.value).startswith("object 'speck', stage smooth: ")


def test_volume_change_beyond_the_bound_is_a_named_failure():
    v, f = real_surface("popliteus_l")  # plain Taubin: -4.4 %
    with pytest.raises(SinewError, match=r"-4\.4 %, more than the 3 % allowed"):
        taubin_smooth(v, f, max_volume_change_percent=3.0)
    _, result = taubin_smooth(v, f, max_volume_change_percent=5.0)
    assert result.volume_change_percent == pytest.approx(0, abs=1e-6)


def test_a_shape_grown_by_the_iterations_is_a_named_failure():
    """Growth is what too many iterations do (N=100000: the intermediate cuneiform +63 %, the
    volume then kept by shrinking the inflated shape); a stronger μ shows it in 300 iterations."""
    v, f = real_surface("intermediate_cuneiform_l")
    with pytest.raises(
        SinewError,
        match=r"object 'cuneiform', stage smooth: smoothing distorted the shape: 300 "
        r"λ\|μ iterations grew the volume by \+24\.0 % \(more than the 10 % "
        r"allowed, smooth_max_volume_growth",
    ):
        taubin_smooth(v, f, mu=-0.36, iterations=300, name="cuneiform")
    _, result = taubin_smooth(v, f, mu=-0.36, iterations=300, max_volume_growth_percent=30.0)
    assert result.taubin_volume_change_percent == pytest.approx(24.0, abs=0.1)
    _, result = taubin_smooth(v, f)  # the defaults: the iterations shrink it a little
    assert -5 < result.taubin_volume_change_percent < 0
