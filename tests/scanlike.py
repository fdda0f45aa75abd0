"""Scan-like test data made from the real surfaces of ``../shared/data`` (issue 13, item 6).

What a segmentation of a real scan gives: a label volume at MRI resolution (1 x 1 x 4 mm, one
label per voxel for the whole scene), surfaces extracted from it, staircase artefacts of the thick
slices, edges and vertices where two sheets of one label touch, surfaces open where the field of
view ends, and small spurious islands. This module makes exactly that from the curated surfaces,
so every fixture has a known answer: the original surface.

1. :func:`voxelise` labels voxel centres by ray parity along z (each voxel column meets each
   surface's triangles at sorted heights; odd count below the centre: inside); later objects
   overwrite earlier ones (bones last, as they are segmented most reliably).
2. :func:`surface_nets` extracts each label's surface (naive surface nets, the method of VTK's
   vtkSurfaceNets3D that 3D Slicer uses for labelmaps): one vertex per cell the surface crosses,
   one quad per voxel edge that changes label. Where two voxels of a label meet only along an
   edge or a corner this gives edges shared by four faces and pinched vertices, as real exports do.
3. :func:`clip` cuts a surface by the field of view (a slab in z): everything outside removed,
   crossing triangles split, so the surface is open with planar rims.
4. :func:`inject_specks` adds islands of single voxels (segmentation noise).

Measures against the known answer: :func:`distances` (mean and 95th percentile of an output's
distance to the original) and :func:`volume_in_slab` (the original's volume inside the field of
view, without closing it: flux of (x, 0, 0), which is zero through the horizontal cut planes).
"""

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

MRI_SPACING = (1.0, 1.0, 4.0)  # mm


@dataclass
class Grid:
    origin: np.ndarray  # centre of voxel (0, 0, 0), mm
    spacing: np.ndarray  # mm
    shape: tuple

    def centres(self, axis):
        return self.origin[axis] + self.spacing[axis] * np.arange(self.shape[axis])


def grid_around(surfaces, spacing=MRI_SPACING, margin=3):
    lo = np.min([v.min(axis=0) for v, _ in surfaces], axis=0)
    hi = np.max([v.max(axis=0) for v, _ in surfaces], axis=0)
    s = np.asarray(spacing, dtype=np.float64)
    # a slightly irrational offset: no voxel centre lies exactly on a triangle edge or vertex
    origin = lo - margin * s + s * 0.5 * (np.sqrt(2.0) - 1.0)
    shape = tuple(int(n) for n in np.ceil((hi - origin) / s).astype(int) + margin + 1)
    return Grid(origin, s, shape)


def _column_crossings(v, f, grid):
    """(column id, z) of every crossing of a vertical ray through a voxel column with a triangle."""
    tri = v[f]
    x0, y0 = grid.origin[:2]
    sx, sy = grid.spacing[:2]
    lo = np.ceil((tri[:, :, :2].min(axis=1) - (x0, y0)) / (sx, sy)).astype(np.int64)
    hi = np.floor((tri[:, :, :2].max(axis=1) - (x0, y0)) / (sx, sy)).astype(np.int64)
    ni, nj = np.maximum(hi - lo + 1, 0).T
    count = ni * nj
    t = np.repeat(np.arange(len(f)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    i = lo[t, 0] + local % np.maximum(ni[t], 1)
    j = lo[t, 1] + local // np.maximum(ni[t], 1)
    px, py = x0 + i * sx, y0 + j * sy
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    d = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    w1 = (px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])
    w2 = (b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        u, w = w1 / d, w2 / d
    hit = (d != 0) & (u >= 0) & (w >= 0) & (u + w <= 1)
    z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + w * (c[:, 2] - a[:, 2])
    ok = hit & (i >= 0) & (i < grid.shape[0]) & (j >= 0) & (j < grid.shape[1])
    return (i * grid.shape[1] + j)[ok], z[ok]


def inside_mask(v, f, grid):
    """Voxels whose centre lies inside the closed surface (ray parity along z)."""
    col, z = _column_crossings(np.asarray(v, np.float64), np.asarray(f, np.int64), grid)
    nx, ny, nz = grid.shape
    zc = grid.centres(2)
    span = float(zc[-1] - zc[0]) + 1e3
    key = np.sort(col * span + (z - zc[0]))
    cols = np.arange(nx * ny)
    below = (
        np.searchsorted(key, cols[:, None] * span + (zc - zc[0])[None, :]) - np.searchsorted(key, cols * span)[:, None]
    )
    return (below % 2 == 1).reshape(nx, ny, nz)


def voxelise(surfaces, grid):
    """int16 label volume: 0 background, k + 1 inside ``surfaces[k]`` (later ones win)."""
    labels = np.zeros(grid.shape, dtype=np.int16)
    for k, (v, f) in enumerate(surfaces):
        labels[inside_mask(v, f, grid)] = k + 1
    return labels


def surface_nets(mask, grid):
    """Triangle surface ``(v, f)`` of a boolean voxel mask, outward oriented (see module notes)."""
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    origin = grid.origin - grid.spacing
    shape = np.array(m.shape)
    cell_shape = shape - 1
    acc = np.zeros((int(np.prod(cell_shape)), 3))
    cnt = np.zeros(int(np.prod(cell_shape)))
    quads = []
    for axis in range(3):
        e = np.zeros(3, dtype=int)
        e[axis] = 1
        a = m[: shape[0] - e[0], : shape[1] - e[1], : shape[2] - e[2]]
        b = m[e[0] :, e[1] :, e[2] :]
        change = a != b
        p = np.argwhere(change)  # edge from sample p to p + e
        out_along = a[change]  # inside at p: the surface faces +axis
        mid = origin + (p + 0.5 * e) * grid.spacing
        u, w = (axis + 1) % 3, (axis + 2) % 3  # (u, w, axis) right-handed
        corners = []
        for du, dw in ((-1, -1), (0, -1), (0, 0), (-1, 0)):
            c = p.copy()
            c[:, u] += du
            c[:, w] += dw
            corners.append(np.ravel_multi_index(c.T, cell_shape))
            np.add.at(acc, corners[-1], mid)
            np.add.at(cnt, corners[-1], 1)
        q = np.stack(corners, axis=1)
        q[~out_along] = q[~out_along][:, ::-1]
        quads.append(q)
    q = np.vstack(quads)
    used = np.flatnonzero(cnt)
    remap = np.full(len(cnt), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v = acc[used] / cnt[used, None]
    q = remap[q]
    f = np.vstack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return v, f


def clip(v, f, z_min=-np.inf, z_max=np.inf):
    """The part of a surface with z_min <= z <= z_max, crossing triangles split (open rims)."""
    for normal_z, bound in ((-1.0, -z_min), (1.0, z_max)):
        if np.isfinite(bound):
            v, f = _clip_half(v, f, normal_z, bound)
    return v, f


def _clip_half(v, f, nz, d):
    """Keep where nz * z <= d."""
    s = nz * v[:, 2] - d
    s = np.where(np.abs(s) < 1e-9, 0.0, s)
    out = s[f] > 0
    n_out = out.sum(axis=1)
    keep = [f[n_out == 0]]
    cross = np.flatnonzero((n_out == 1) | (n_out == 2))
    fc, oc = f[cross], out[cross]
    # roll each crossing face so that its lone vertex (the one on its own side) comes first
    lone = np.where(n_out[cross] == 1, np.argmax(oc, axis=1), np.argmin(oc, axis=1))
    idx = (lone[:, None] + np.arange(3)[None, :]) % 3
    fc = np.take_along_axis(fc, idx, axis=1)
    a, b, c = fc.T
    ends = np.concatenate([np.stack([a, b], 1), np.stack([c, a], 1)])
    lo, hi = ends.min(axis=1), ends.max(axis=1)
    keys, inv = np.unique(lo * len(v) + hi, return_inverse=True)
    ka, kb = keys // len(v), keys % len(v)
    t = s[ka] / (s[ka] - s[kb])
    new_v = v[ka] + t[:, None] * (v[kb] - v[ka])
    new_v[:, 2] = d / nz
    p_ab, p_ca = np.split(len(v) + inv.reshape(-1), 2)
    one_in = n_out[cross] == 2  # the lone vertex is inside: one triangle stays
    keep.append(np.stack([a, p_ab, p_ca], 1)[one_in])
    two = ~one_in  # the lone vertex is outside: a quad p_ab, b, c, p_ca stays
    keep.append(np.stack([p_ab, b, c], 1)[two])
    keep.append(np.stack([p_ab, c, p_ca], 1)[two])
    v = np.vstack([v, new_v])
    f = np.vstack(keep)
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def inject_specks(labels, label, count, rng, *, size=(2, 2, 1), clearance=2, allowed=None):
    """Islands of ``size`` voxels of ``label`` near (not touching) its region, ``count`` of them
    (fewer if there is no room); returns ``(labels, placed)``."""
    region = labels == label
    near = ndimage.binary_dilation(region, iterations=clearance + 4)
    far_enough = ~ndimage.binary_dilation(region, iterations=clearance)
    free = near & far_enough & (labels == 0) & (True if allowed is None else allowed)
    # a speck's whole box must be free
    box = np.ones(size, dtype=bool)
    fits = (
        ndimage.binary_erosion(free, structure=box, origin=tuple(-(n // 2) for n in size))
        if any(n > 1 for n in size)
        else free
    )
    candidates = np.argwhere(fits)
    out = labels.copy()
    placed = []
    for p in candidates[rng.permutation(len(candidates))]:
        if len(placed) == count:
            break
        if all(np.abs(p - q).max() > max(size) + 2 for q in placed):
            out[p[0] : p[0] + size[0], p[1] : p[1] + size[1], p[2] : p[2] + size[2]] = label
            placed.append(p)
    return out, len(placed)


def inject_touching(labels, label, count, rng, *, allowed=None):
    """Add ``count`` voxels of ``label`` that meet its region only along a voxel edge: two sheets
    touching along one edge (an edge of four faces in the extracted surface)."""
    region = (labels == label).astype(np.int16)
    faces6 = ndimage.generate_binary_structure(3, 1).astype(np.int16)
    edges18 = ndimage.generate_binary_structure(3, 2).astype(np.int16) - faces6
    face_nb = ndimage.convolve(region, faces6, mode="constant")
    edge_nb = ndimage.convolve(region, edges18, mode="constant")
    candidates = np.argwhere((labels == 0) & (face_nb == 0) & (edge_nb == 1) & (True if allowed is None else allowed))
    out = labels.copy()
    placed = []
    for p in candidates[rng.permutation(len(candidates))]:
        if len(placed) == count:
            break
        if all(np.abs(p - q).max() > 3 for q in placed):
            out[tuple(p)] = label
            placed.append(p)
    return out, len(placed)


@dataclass
class ScanLike:
    names: list
    originals: dict  # name -> (v, f) of the curated surface
    surfaces: dict  # name -> (v, f) as a segmentation of the scan gives it
    grid: Grid
    labels: np.ndarray
    specks: dict  # name -> islands injected
    touching: dict  # name -> voxels injected that touch the region along an edge only
    z_range: tuple  # field of view


def scan_like(named_surfaces, *, spacing=MRI_SPACING, z_min=-np.inf, z_max=np.inf, specks=0, touching=0, seed=13):
    """The scene ``{name: (v, f)}`` as a 1 x 1 x 4 mm segmentation gives it (see module notes):
    ``specks`` islands and ``touching`` edge-touching voxels injected per object."""
    names = list(named_surfaces)
    surfaces = [named_surfaces[n] for n in names]
    grid = grid_around(surfaces, spacing)
    labels = voxelise(surfaces, grid)
    rng = np.random.default_rng(seed)
    injected, touched = {}, {}
    # defects go inside the field of view (two slices clear of its ends), where they survive
    zc = grid.centres(2)
    allowed = np.broadcast_to(
        ((zc > z_min + 2 * grid.spacing[2]) & (zc < z_max - 2 * grid.spacing[2]))[None, None, :], grid.shape
    )
    for k, name in enumerate(names):
        labels, injected[name] = inject_specks(labels, k + 1, specks, rng, allowed=allowed) if specks else (labels, 0)
        labels, touched[name] = (
            inject_touching(labels, k + 1, touching, rng, allowed=allowed) if touching else (labels, 0)
        )
    out = {}
    for k, name in enumerate(names):
        v, f = surface_nets(labels == k + 1, grid)
        if len(f):
            v, f = clip(v, f, z_min, z_max)
        out[name] = (v, f)
    return ScanLike(names, dict(named_surfaces), out, grid, labels, injected, touched, (z_min, z_max))


# ----------------------------------------------------------------------------------------------
# measures against the known answer


def point_triangle_distance(p, a, b, c):
    """Exact distances from points p to triangles (a, b, c), row by row (Ericson's regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        closest = a + v[:, None] * ab + w[:, None] * ac
        # vertex regions
        closest = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, closest)
        closest = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, closest)
        closest = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, closest)
        # edge regions
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        closest = np.where(e_ab[:, None], a + t_ab[:, None] * ab, closest)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        closest = np.where(e_ac[:, None], a + t_ac[:, None] * ac, closest)
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
        e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        closest = np.where(e_bc[:, None], b + t_bc[:, None] * (c - b), closest)
    return np.linalg.norm(p - closest, axis=1)


def distance_to_surface(points, v, f, k=16):
    """Distance from each point to the surface (v, f): exact to the nearest of the k triangles
    whose centroids are closest (the nearest triangle is among them on any reasonable mesh)."""
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    tree = cKDTree(v[f].mean(axis=1))
    k = min(k, len(f))
    _, idx = tree.query(points, k=k)
    idx = idx.reshape(len(points), k)
    p = np.repeat(points, k, axis=0)
    t = idx.reshape(-1)
    d = point_triangle_distance(p, v[f[t, 0]], v[f[t, 1]], v[f[t, 2]]).reshape(len(points), k)
    return d.min(axis=1)


def distances(out_v, out_f, orig_v, orig_f, *, z_range=(-np.inf, np.inf), tol=1e-6):
    """``(mean, 95th percentile)`` distance (mm) of an output surface to the original, over its
    vertices and face centroids, leaving out the caps on the field of view's planes."""
    points = np.vstack([out_v, np.asarray(out_v)[out_f].mean(axis=1)])
    off_cut = np.ones(len(points), dtype=bool)
    for z in z_range:
        if np.isfinite(z):
            off_cut &= np.abs(points[:, 2] - z) > tol
    d = distance_to_surface(points[off_cut], orig_v, orig_f)
    return float(d.mean()), float(np.percentile(d, 95))


def volume_in_slab(v, f, z_min=-np.inf, z_max=np.inf):
    """Volume (mm^3) of a closed outward surface's solid between two horizontal planes: the
    flux of (x, 0, 0) through the clipped surface; the cut planes add none (their normal is z)."""
    cv, cf = clip(np.asarray(v, np.float64), np.asarray(f, np.int64), z_min, z_max)
    tri = cv[cf]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # twice the area, outward
    return float((0.5 * n[:, 0] * tri[:, :, 0].mean(axis=1)).sum())


# ----------------------------------------------------------------------------------------------
# a scan-like dataset for ./sinew run


def _mapped(indices, original_v, scan_v, tree, reach):
    """Original vertex indices -> the scan-like vertices nearest to them (within ``reach`` mm)."""
    d, idx = tree.query(original_v[np.asarray(indices, dtype=np.int64)])
    return sorted(set(idx[d <= reach].tolist()))


def write_dataset(manifest_path, out_dir, *, z_min=-np.inf, z_max=np.inf, specks=2, touching=2, reach=3.0):
    """Write the scan-like version of a ``sinew-dataset/1`` manifest into ``out_dir``: PLY surfaces
    and a manifest whose attachments and tendons are moved to the nearest scan-like vertices.
    Objects outside the field of view are left out, and so are attachments and missing tendons
    towards them. Returns the manifest's path."""
    import json
    from pathlib import Path

    from core.dataset import load_manifest
    from core.surface_io import write_ply

    manifest_path = Path(manifest_path)
    data = load_manifest(manifest_path)
    doc = json.loads(manifest_path.read_text())
    entries = {e["name"]: e for e in doc["objects"]}
    s = scan_like(
        {o.name: (o.vertices, o.faces) for o in data.objects},
        z_min=z_min,
        z_max=z_max,
        specks=specks,
        touching=touching,
    )
    present = {n for n in s.names if len(s.surfaces[n][1])}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    objects = []
    for obj in data.objects:
        if obj.name not in present:
            continue
        v, f = s.surfaces[obj.name]
        write_ply(out_dir / f"{obj.name}.ply", v, f)
        tree = cKDTree(v)
        entry = {"name": obj.name, "role": obj.role, "surface": f"{obj.name}.ply"}
        attachments = [
            {"bone": a.bone, "vertices": _mapped(a.vertices, obj.vertices, v, tree, reach)}
            for a in obj.attachments
            if a.bone in present
        ]
        attachments = [a for a in attachments if len(a["vertices"]) >= 4]
        if attachments:
            entry["attachments"] = attachments
        tendons = [{"vertices": _mapped(t, obj.vertices, v, tree, reach)} for t in obj.tendons]
        tendons = [t for t in tendons if len(t["vertices"]) >= 4]
        if tendons:
            entry["tendons"] = tendons
        towards = entries[obj.name].get("missing_tendon", {}).get("towards")
        if towards in present:
            entry["missing_tendon"] = {"towards": towards}
        objects.append(entry)
    name = f"{doc['name']}_scan"
    out = {
        "format": doc["format"],
        "name": name,
        "units": doc.get("units", "mm"),
        "superior": doc.get("superior", "+z"),
        # the manifest schema knows no extra keys: how it was made goes into the description
        "description": f"scan-like {doc['name']}: {' x '.join(f'{x:g}' for x in MRI_SPACING)} mm voxels, "
        f"field of view z {z_min:g} to {z_max:g} mm, {specks} specks, {touching} touching",
        "objects": objects,
    }
    path = out_dir / f"{name}.json"
    path.write_text(json.dumps(out, indent=1))
    return path


def main(argv=None):
    import argparse
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    ap = argparse.ArgumentParser(description="Write a scan-like (1 x 1 x 4 mm) version of a dataset manifest")
    ap.add_argument("manifest")
    ap.add_argument("out_dir")
    ap.add_argument("--z-min", type=float, default=-np.inf)
    ap.add_argument("--z-max", type=float, default=np.inf)
    ap.add_argument("--specks", type=int, default=2)
    ap.add_argument("--touching", type=int, default=2)
    args = ap.parse_args(argv)
    print(
        write_dataset(
            args.manifest, args.out_dir, z_min=args.z_min, z_max=args.z_max, specks=args.specks, touching=args.touching
        )
    )


if __name__ == "__main__":
    main()
