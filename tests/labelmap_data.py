"""A label map made from the real surfaces of a scene manifest, with a known answer (issue 14).

Each surface is voxelised (voxel centres inside by ray parity along the grid's k axis:
``tests.scanlike.inside_mask``) at 1 x 1 x 4 mm on a grid that is rotated, mirrored
(axes swapped and flipped) and offset against the surfaces' frame, one label per voxel (bones
last: they win where surfaces overlap). The file's affine maps voxel indices back to the
surfaces' frame, so extracted surfaces must land on the originals.
"""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from core.surface_io import read_surface
from tests.scanlike import Grid, inside_mask

SPACING = np.array([1.0, 1.0, 4.0])


def rotation(z_deg=20.0, x_deg=6.0):
    cz, sz = np.cos(np.radians(z_deg)), np.sin(np.radians(z_deg))
    cx, sx = np.cos(np.radians(x_deg)), np.sin(np.radians(x_deg))
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])
    rx = np.array([[1.0, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ rx


@dataclass
class SceneLabelMap:
    data: np.ndarray  # int16 labels in file index order
    affine: np.ndarray  # file index -> surfaces' frame (RAS mm)
    names: list  # label k + 1 -> names[k]
    roles: list
    surfaces: dict  # name -> (vertices, faces) originals
    manifest: dict  # the scene manifest


def scene_labelmap(manifest_path, spacing=SPACING, margin=3):
    manifest_path = Path(manifest_path)
    doc = json.loads(manifest_path.read_text())
    entries = sorted(doc["objects"], key=lambda o: o["role"] == "bone")  # bones last: they win
    surfaces = {o["name"]: read_surface(manifest_path.parent / o["surface"]) for o in doc["objects"]}
    rot = rotation()
    local = {n: (v @ rot, f) for n, (v, f) in surfaces.items()}  # into the grid's axes: v_local = R^T v
    lo = np.min([v.min(axis=0) for v, _ in local.values()], axis=0)
    hi = np.max([v.max(axis=0) for v, _ in local.values()], axis=0)
    origin = lo - margin * spacing + spacing * 0.5 * (np.sqrt(2.0) - 1.0)  # no centre on a vertex
    shape = tuple(int(n) for n in np.ceil((hi - origin) / spacing).astype(int) + margin + 1)
    grid = Grid(origin, np.asarray(spacing, dtype=np.float64), shape)
    labels = np.zeros(shape, dtype=np.int16)
    order = [o["name"] for o in doc["objects"]]
    for entry in entries:
        v, f = local[entry["name"]]
        labels[inside_mask(v, f, grid)] = order.index(entry["name"]) + 1
    # file axes: (a, b, c) = grid (ny-1-j, nx-1-i, k): x and y swapped and both flipped (det -1)
    nx, ny, _ = shape
    data = np.ascontiguousarray(np.transpose(labels[::-1, ::-1, :], (1, 0, 2)))
    permute = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # grid index from file index
    shift = np.array([nx - 1.0, ny - 1.0, 0.0])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag(spacing) @ permute
    affine[:3, 3] = rot @ (origin + spacing * shift)
    return SceneLabelMap(
        data=data,
        affine=affine,
        names=order,
        roles=[o["role"] for o in doc["objects"]],
        surfaces=surfaces,
        manifest=doc,
    )


def distances(vertices, faces, reference, steps=6):
    """(mean, 95th percentile) distance (mm) of ``vertices`` to the reference surface, sampled on a
    barycentric grid of ``steps`` per edge in each reference triangle (edges ~1 mm: samples
    ~0.2 mm apart, so the sampling adds ~0.05 mm)."""
    rv, rf = reference
    ij = np.array([(i, j) for i in range(steps + 1) for j in range(steps + 1 - i)], dtype=np.float64) / steps
    weights = np.column_stack([1.0 - ij.sum(axis=1), ij])  # (samples, 3)
    points = np.einsum("sk,tkd->tsd", weights, rv[rf]).reshape(-1, 3)
    d = cKDTree(points).query(vertices)[0]
    return float(d.mean()), float(np.percentile(d, 95))
