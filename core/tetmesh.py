"""Tetrahedral meshing of one closed surface (paper 3.7), with three backends behind one function.

``tetrahedralize(vertices, faces, sizing=...)`` returns ``(nodes, tets, TetResult)``; every tet
has positive signed volume (``det[b-a, c-a, d-a] > 0``), no tet has fewer than two face
neighbours, tiny disconnected pieces are gone and every node is used.

Backends
--------
``gmsh`` (the default): the surface is remeshed to near-equilateral triangles of one edge length
(Botsch-Kobbelt isotropic remeshing, gpytoolbox's C++ ``remesh_botsch``, MIT), offset along its
normals so that it encloses the input's volume again, and gmsh 4.15's HXT (GPL-2.0-or-later) fills
it with tets (Delaunay refinement plus its optimiser). The edge follows Table 1
(:func:`surface_edge_length`): at most sqrt(3) x facet size, cell size, sqrt(8 R x facet distance)
(R: the 10th percentile of the local radii of curvature) and the mean thickness 2V/A. Why not gmsh's
own re-parametrisation (``classifySurfaces`` + ``createGeometry``, curvature sizing) took 4-16 s
per object and lost 7 % of tibia_l's volume; gmsh on the segmentation's own ~1 mm triangles gives
4-200x Table 1's tet count (soleus_l 224k, tibia_l 598k). Thin structures: see :func:`_mesh_gmsh`
(the edge from the thickness; a part the remesher shrank keeps a half-edge remesh's or the
input's vertices; halving; the input surface as it is), reported in ``TetResult.refinement``. Wheels: gmsh py3-none for
linux-x64, windows-x64 and macos-arm64 (any Python), gpytoolbox cp311 and cp313 for all three.
:func:`import_gmsh` finds gmsh's library where Blender's extension installer leaves it.

``cgal`` (optional, only where the ``cgal`` package imports: it has no wheels for Python 3.13):
CGAL Mesh_3 (the paper's mesher) on a ``Polyhedral_mesh_domain_3``, criteria from :class:`Sizing`
(paper Table 1). The Polyhedron_3 is built by writing an OFF file and letting CGAL read it (0.1 s for 28k
triangles; the Python-level incremental builder would cost a SWIG call per vertex index), the
result is read back from CGAL's Medit output with numpy (0.1 s), not by iterating cells in Python.

Both need a closed, consistently oriented, manifold surface free of self-intersections
(:func:`surface_problem`: Sinew's own checks and the detector of stage 4, 0.03-0.4 s).

``tetwild``: fTetWild through pytetwild 0.2.3, which accepts surfaces with holes, self-intersections
or non-manifold edges. Its run time grows steeply with the number of input triangles (tibia_l,
59k triangles, edge 15 mm: not done after 400 s; the same surface simplified to 4k triangles: 19 s,
to 2.4k: 8-11 s) and with the number of output tets (soleus_l on 4.4k triangles: edge 5 mm, 16k
tets, 28 s; edge 3 mm, 72k tets, 122 s). The defaults (:func:`tetwild_parameters`) are therefore:

- ``presimplify`` = facet distance: the surface is first simplified by manifold3d within that
  distance (0.1 s; soleus_l 28k -> 4.4k triangles, tibia_l 59k -> 2.4k); skipped when manifold3d
  refuses the surface (holes, non-manifold edges), then fTetWild's own simplification does it;
- ``epsilon`` (envelope, relative to the bounding-box diagonal) = facet distance, CGAL's bound;
- ``edge_length_abs`` = min(facet size, 1.2 x cell size): 3.6 mm for muscle (44k tets on
  soleus_l against CGAL's 54k), 15 mm for bone;
- ``coarsen=True`` (soleus_l at 4 mm: 30k tets in 32 s instead of 48k in 40 s);
- pytetwild's own ``stop_energy=10, num_opt_iter=80``: the cheaper 20/10 saves a third of the
  time on soleus_l but leaves slivers (min dihedral 3 deg instead of 9 deg), bad for a solver.

Measured with ``bench/bench_tetmesh.py`` (2 shared cores, busy; Table 1 sizing per role; "1%":
the 1st percentile of the dihedral angles; vol: tets / input surface):

    object               mesher   time s   tets    min dih  1% dih  vol
    soleus_l             gmsh       3.3    49828    14.7    20.1   1.000
    soleus_l             cgal       3.5    56382    12.0    16.2   0.996
    soleus_l             tetwild  363.9    43926     9.8    23.3   0.992
    soleus_l             tetgen    11.3    80982     1.4    13.4   1.000   (input triangles)
    tibia_l              gmsh       2.6     7403    14.9    20.0   0.999
    tibia_l              cgal       6.2     3270     5.0     7.4   0.980
    tibia_l              tetwild   26.4     1761     8.5    11.2   0.968
    fibula_l             gmsh       1.2     2429    14.7    19.9   0.996
    fibula_l             cgal       1.1     1941     5.2    10.1   0.920
    tibialis_anterior_l  gmsh       3.0    13659    14.4    19.9   1.000
    tibialis_anterior_l  cgal       4.1    15360    12.0    16.2   0.989
    gastrocnemius_med.   gmsh       5.0    31907    13.9    20.2   1.000
    gastrocnemius_med.   cgal      11.2    35063    12.0    16.4   0.994

gmsh on the input's own triangles: 1.7-6.9x gmsh's time on tibia_l/soleus_l, 4-80x the tets; TetGen
on the remeshed surface: min dihedral 1.8-3.1 degrees (its quality switch does not remove slivers).
gmsh was chosen: wheels for every platform and Python, as fast as CGAL or faster, better angles
and volume, GPL-2.0-or-later (TetGen: AGPL; fTetWild: 9-110x slower; CGAL: no 3.13 wheels).

fTetWild's raw tets all come out with negative volume (checked on every run above: all
reoriented); CGAL's and gmsh's come out positive. All are checked and fixed per tet, never assumed.

`auto` picks gmsh when the surface is clean, otherwise fTetWild; when gmsh cannot be loaded, CGAL
(if installed), else fTetWild; the reason is in the result. A surface gmsh cannot mesh at all
goes to fTetWild too.

Native crashes: every backend is C++; a segfault would take Blender with it.
:func:`tetrahedralize_in_subprocess` runs the same call in another Python process
(:mod:`core.workers`), which turns a crash, a timeout or running out of memory into a
:class:`SinewError`; the worker checks the input (:func:`check_mesh_input`) before meshing and the
output (:func:`check_tet_output`) after.

Time (issue 19, the whole left leg's 63 surfaces as the overlap stage leaves them, one process,
1.14 M tets): of ~70 s, gmsh's ``generate(3)`` takes 8-9 s and the remesher (``remesh_botsch``)
~37 s; the rest is Sinew's numpy (checks, edge length, cleanup, quality: each input measure is
computed once, see :class:`_Surface`) and self-intersection checks of the remeshes.
"""

import contextlib
import importlib.util
import os
import re
import sys
import tempfile
import threading
import time
import types
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cached_property
from math import sqrt
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .dataset import SOFT_TISSUE_ROLES
from .errors import SinewError
from .parameters import defaults
from .workers import Worker, crash_here_if_injected
from .mesh import (
    as_surface,
    cross,
    face_components,
    face_normals,
    remove_unused_vertices,
    signed_volume,
    topology,
    triangle_angles,
    unique_edges,
    winding_numbers,
)

STAGE = "tetmesh"
BACKENDS = ("auto", "gmsh", "cgal", "tetwild")
MIN_PIECE_FRACTION = 0.01  # pieces below this fraction of the largest piece's volume are removed
EXUDE_TIME_LIMIT_S = 10.0  # CGAL sliver exudation: at most this long per mesh...
EXUDE_SLIVER_BOUND_DEG = 10.0  # ...and done once every dihedral angle is above this
PERTURB_TIME_LIMIT_S = 10.0  # CGAL sliver perturbation: at most this long per mesh
# gmsh path (see surface_edge_length and remesh_surface)
CURVATURE_PERCENTILE = 10  # the facet distance bound uses this percentile of the vertices' radii
MIN_CURVATURE_EDGE_MM = 1.0  # creases (boolean cuts) have radius ~0: they do not set the edge alone
MIN_EDGE_MM = 0.2
REMESH_ITERATIONS = 5  # 10 gives the same tet quality (soleus_l) at 1.5x the time
PRESIMPLIFY_FACTOR = 4  # simplify first when the input has this many times the target triangles
PRESIMPLIFY_DISTANCE = 0.4  # ...within this fraction of the facet distance
REMESH_MIN_ANGLE_DEG = 20.0  # a remesh with a smaller triangle angle failed (a good one: 33-41)
THIN_REFINEMENTS = 2  # halvings of the edge for surfaces that yield no or too few tets
THIN_VOLUME_TOLERANCE = 0.1  # the tets must keep the surface's volume to within this fraction
THIN_MIN_DIHEDRAL_DEG = 5.0  # ...with no dihedral angle below this, else a finer remesh is tried
SLIVER_HALVINGS = 1  # halvings tried for slivers (each: 8x the tets)
FAR_FRACTION = 0.01  # this fraction of input vertices off the remesh is a rounded corner


@dataclass(frozen=True, kw_only=True)
class Sizing:
    """CGAL Mesh_3 criteria (angles in degrees, lengths in mm) and where CGAL's sliver
    perturbation (it raises the worst dihedral angles, at a cost) may stop: once every dihedral
    angle is above ``perturb_bound`` degrees (0: CGAL's own criterion, as far as it gets)."""

    facet_angle: float = 30.0
    facet_size: float
    facet_distance: float
    cell_radius_edge: float
    cell_size: float
    perturb_bound: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


# Paper Appendix B, Table 1. Muscles deform, so they get the fine cells; bones are rigid bodies
# in the simulation, so only their surface needs resolving. Their tets never deform either
# (FEBio: rigid bodies; CalculiX: every bone node fixed), so their perturbation stops at 5 degrees:
# run to the end on their coarse, flat-celled meshes it took 3-20 s per bone (tibia_l: 7 s of
# 7.3 s) for 6-11 degrees; stopped at 5 it takes 0.03-0.2 s (without it: 2-6 degrees).
def sizing_from_parameters(role: str, params: dict) -> Sizing:
    """The sizing of a role from a parameter table (core.parameters): ``bone_*`` for bones,
    ``muscle_*`` for the soft tissues."""
    prefix = "bone" if role == "bone" else "muscle"
    return Sizing(**{f.name: params[f"{prefix}_{f.name}"] for f in fields(Sizing)})


# The values are the parameter table's (core.parameters: muscle_*, bone_*).
MUSCLE_SIZING = sizing_from_parameters("muscle", defaults())
BONE_SIZING = sizing_from_parameters("bone", defaults())


def sizing_for_role(role: str) -> Sizing:
    """Table 1 sizing for a role. Tendons, ligaments and cartilage are soft tissue that deforms in
    the simulation, so they are meshed like muscle; only bones get the coarse bone sizing."""
    if role == "bone":
        return BONE_SIZING
    if role in SOFT_TISSUE_ROLES:
        return MUSCLE_SIZING
    raise SinewError(f"no tet sizing for role {role!r}", stage=STAGE)


@dataclass
class TetResult:
    backend: str
    reason: str  # why this backend ran (auto choice or user request)
    input_faces: int  # surface triangles the mesher got (after any pre-simplification)
    nodes: int
    elements: int
    inverted: int  # tets with non-positive volume after the orientation fix; must be 0
    reoriented: int  # tets the backend delivered with negative volume (fixed by a swap)
    loose_removed: int  # tets with < 2 face neighbours or at a pinched boundary edge, removed until none were left
    pieces_removed: int  # small disconnected pieces removed
    min_dihedral_deg: float
    max_radius_edge: float
    volume_mm3: float
    surface_volume_mm3: float
    seconds: float
    sizing: dict = field(default_factory=dict)
    surface_edge_mm: float = 0.0  # gmsh: edge length of the remeshed surface (0: not remeshed)
    refinement: str = ""  # gmsh: what was done for a thin structure ("": nothing needed)

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class _Surface:
    """A surface and its measures, each computed once when first asked for: the stage needs the
    input's volume, edges, components and face centroids again for every remesh it tries."""

    def __init__(self, vertices, faces):
        self.v, self.f = vertices, faces
        # plain remeshes by (edge, facet distance): a thin part asks for the half-edge remesh
        # twice, once for its local refinement and once when the edge is halved
        self.remeshes = {}

    @cached_property
    def volume(self):
        return signed_volume(self.v, self.f)

    @cached_property
    def area(self):
        return surface_area(self.v, self.f)

    @cached_property
    def edges(self):
        return unique_edges(self.f)

    @cached_property
    def topology(self):
        return topology(self.f, self.edges)

    @cached_property
    def used(self):
        return np.unique(self.f)

    @cached_property
    def centroids(self):
        return self.v[self.f].mean(axis=1)

    @cached_property
    def curvature_radii(self):
        return _curvature_radii(self)


def tetrahedralize(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    sizing: Sizing = MUSCLE_SIZING,
    backend: str = "auto",
    tetwild_options: dict | None = None,
    min_piece_fraction: float = MIN_PIECE_FRACTION,
    name: str | None = None,
    free_of_self_intersections: bool = False,
) -> tuple[np.ndarray, np.ndarray, TetResult]:
    """Tet-mesh the solid bounded by ``(vertices, faces)``: ``(nodes (n,3) float64, tets (k,4) int64,
    TetResult)``. ``tetwild_options`` override :func:`tetwild_parameters` (keys of
    ``pytetwild.tetrahedralize`` plus ``presimplify``). ``free_of_self_intersections``: the caller
    has found these very arrays free of self-intersections (the batch checks every surface the
    overlap stage stores), so that check (0.1 s on 45k triangles) is not done again."""
    start = time.perf_counter()
    v, f = as_surface(vertices, faces, name=name, stage=STAGE)
    return _tetrahedralize(
        _Surface(v, f),
        start=start,
        sizing=sizing,
        backend=backend,
        tetwild_options=tetwild_options,
        min_piece_fraction=min_piece_fraction,
        name=name,
        free_of_self_intersections=free_of_self_intersections,
    )


def _tetrahedralize(
    surface, *, start, sizing, backend, tetwild_options, min_piece_fraction, name, free_of_self_intersections
):
    v, f = surface.v, surface.f
    if backend not in BACKENDS:
        raise SinewError(f"unknown tet backend {backend!r} (one of {', '.join(BACKENDS)})", obj=name, stage=STAGE)
    if not isinstance(sizing, Sizing):
        raise SinewError("sizing must be a core.tetmesh.Sizing", obj=name, stage=STAGE)
    problem = _surface_problem(surface, free_of_self_intersections) if backend != "tetwild" else None
    if backend in ("gmsh", "cgal") and problem:
        raise SinewError(
            f"{backend} needs a clean closed surface, but it {problem}; use the tetwild backend", obj=name, stage=STAGE
        )
    used, reason = backend, "requested"
    if backend == "auto":
        used, reason = _auto_choice(problem)
    refinement, surface_edge, raw = "", 0.0, None
    if used == "tetwild":
        nodes, tets, input_faces = _mesh_tetwild(v, f, sizing, tetwild_options or {}, name)
    elif used == "gmsh":
        try:
            nodes, tets, input_faces, surface_edge, refinement, raw = _mesh_gmsh(surface, sizing, name)
        except SinewError as err:
            if backend != "auto":
                raise
            used, reason = "tetwild", f"auto: {err.message}"
            nodes, tets, input_faces = _mesh_tetwild(v, f, sizing, tetwild_options or {}, name)
    else:
        with tempfile.TemporaryDirectory(prefix="sinew_tetmesh_") as tmp:
            nodes, tets = _mesh_cgal_shells(v, f, sizing, tmp, name)
        input_faces = len(f)
    if len(tets) == 0:
        raise SinewError(f"{used} produced no tetrahedra", obj=name, stage=STAGE)
    raw_count = len(nodes)
    nodes, tets, reoriented, loose, pieces = clean_tets(
        nodes, tets, min_piece_fraction=min_piece_fraction, volumes=None if raw is None else raw[0]
    )
    if len(tets) == 0:
        raise SinewError(f"no tetrahedra left after removing loose ones ({used})", obj=name, stage=STAGE)
    if raw is not None and reoriented == loose == pieces == 0 and len(nodes) == raw_count:
        q = _quality(*raw)  # the cleanup changed nothing: the same arrays as measured while meshing
    else:
        q = tet_quality(nodes, tets)
    result = TetResult(
        backend=used,
        reason=reason,
        input_faces=int(input_faces),
        nodes=int(len(nodes)),
        elements=int(len(tets)),
        inverted=q["inverted"],
        reoriented=reoriented,
        loose_removed=loose,
        pieces_removed=pieces,
        min_dihedral_deg=q["min_dihedral_deg"],
        max_radius_edge=q["max_radius_edge"],
        volume_mm3=q["volume_mm3"],
        surface_volume_mm3=surface.volume,
        seconds=time.perf_counter() - start,
        sizing=sizing.as_dict(),
        surface_edge_mm=float(surface_edge),
        refinement=refinement,
    )
    return nodes, tets, result


def _auto_choice(problem):
    """``(backend, reason)`` of the 'auto' choice: gmsh for clean surfaces, fTetWild for defects;
    CGAL (if installed), then fTetWild, when gmsh cannot be loaded (the reason says why)."""
    if problem:
        return "tetwild", f"auto: surface {problem}"
    missing = gmsh_unavailable()
    if missing is None:
        return "gmsh", "auto: clean closed surface"
    if cgal_available():
        return "cgal", f"auto: clean closed surface, gmsh unavailable ({missing})"
    return "tetwild", f"auto: clean closed surface, but gmsh unavailable ({missing}): fTetWild, slower"


def surface_problem(vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """``None`` if gmsh or CGAL can mesh the surface (closed, oriented, manifold, free of
    self-intersections), else what is wrong with it (for messages)."""
    v, f = as_surface(vertices, faces, stage=STAGE)
    return _surface_problem(_Surface(v, f))


def _surface_problem(surface, free_of_self_intersections=False):
    from .self_intersections import find_self_intersections

    topo = surface.topology
    if topo.boundary_edges:
        return f"has {topo.boundary_edges} boundary edges (holes)"
    if topo.nonmanifold_edges:
        return f"has {topo.nonmanifold_edges} non-manifold edges"
    if topo.misoriented_edges:
        return f"has {topo.misoriented_edges} inconsistently oriented edges"
    pinched = nonmanifold_vertices(surface.f, edge_ids=surface.edges[1], used=surface.used)
    if pinched:
        return f"has {pinched} non-manifold vertices (sheets touching at a vertex)"
    if not free_of_self_intersections and len(find_self_intersections(surface.v, surface.f)):
        return "intersects itself"
    return None


def nonmanifold_vertices(
    faces: np.ndarray, *, edge_ids: np.ndarray | None = None, used: np.ndarray | None = None
) -> int:
    """Vertices whose faces form more than one fan (umbrella), on an edge-manifold surface: the
    corners of a vertex are joined across the edges they share, one component per fan.
    ``edge_ids`` (:func:`unique_edges`' second array), ``used`` (``np.unique(faces)``): when the
    caller has them already."""
    f = np.asarray(faces, dtype=np.int64)
    inv = unique_edges(f)[1] if edge_ids is None else edge_ids
    corner = np.arange(3 * len(f)).reshape(-1, 3)
    # half-edge k of face i runs f[i, k] -> f[i, k+1]; its two ends are corners k and k+1
    start_corner, end_corner = corner.ravel(), np.roll(corner, -1, axis=1).ravel()
    order = np.argsort(inv, kind="stable")
    same = inv[order[1:]] == inv[order[:-1]]
    a, b = order[:-1][same], order[1:][same]  # the two half-edges of each interior edge
    # opposite half-edges: a's start vertex is b's end vertex
    rows = np.concatenate([start_corner[a], end_corner[a]])
    cols = np.concatenate([end_corner[b], start_corner[b]])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * len(f), 3 * len(f)))
    fans = connected_components(graph, directed=False)[0]
    return int(fans - len(np.unique(f) if used is None else used))


def cgal_available() -> bool:
    try:
        import CGAL.CGAL_Mesh_3  # noqa: F401
    except ImportError:
        return False
    return True


# --- gmsh -----------------------------------------------------------------------------------------


def surface_edge_length(vertices: np.ndarray, faces: np.ndarray, sizing: Sizing) -> tuple[float, str]:
    """``(edge length in mm, what bounds it)`` of the remeshed surface for gmsh, from the sizing:

    - ``facet_size`` is CGAL's bound on the radius of a surface facet's Delaunay ball; an
      equilateral triangle of circumradius r has edges sqrt(3) r;
    - ``cell_size`` bounds a tet's circumradius; a regular tet of edge a has circumradius
      0.61 a, so edges of ``cell_size`` keep it with room for the shapes a mesher makes (muscle:
      3 mm, which gives CGAL's tet count on the real muscles, below);
    - ``facet_distance``: a chord of length h on a radius R is sqrt(h^2/(8R)) deep, so
      h = sqrt(8 R facet_distance), with R the 10th percentile of the local radii of curvature;
    - thin structures: the edge is at most the mean thickness 2V/A (a slab of thickness t: t),
      so that a cartilage a few voxels thick still gets tets across it."""
    return _edge_length(_Surface(vertices, faces), sizing)


def _edge_length(surface, sizing):
    bounds = {"facet size": sqrt(3.0) * sizing.facet_size, "cell size": sizing.cell_size}
    radius = np.percentile(surface.curvature_radii, CURVATURE_PERCENTILE)
    bounds["facet distance"] = max(MIN_CURVATURE_EDGE_MM, sqrt(8.0 * radius * sizing.facet_distance))
    bounds["thickness"] = 2.0 * surface.volume / surface.area
    why = min(bounds, key=bounds.get)
    return max(MIN_EDGE_MM, bounds[why]), why


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    return 0.5 * float(np.linalg.norm(face_normals(vertices, faces, unit=False), axis=1).sum())


def curvature_radii(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per vertex, the smallest radius of curvature over its edges: edge length / angle between
    the two vertex normals (area-weighted)."""
    return _curvature_radii(_Surface(vertices, faces))


def _curvature_radii(surface):
    vertices, (edges, _) = surface.v, surface.edges
    normals = vertex_normals(vertices, surface.f)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", normals[edges[:, 0]], normals[edges[:, 1]]), -1.0, 1.0))
    k = angle / np.maximum(length, 1e-12)
    # each vertex's largest k over its edges (all k >= 0): one sort and a segmented maximum
    # (np.maximum.at is 10x slower)
    ends = edges.T.ravel()
    order = np.argsort(ends, kind="stable")
    ends = ends[order]
    starts = np.flatnonzero(np.concatenate([[True], ends[1:] != ends[:-1]]))
    curvature = np.zeros(len(vertices))
    curvature[ends[starts]] = np.maximum.reduceat(np.tile(k, 2)[order], starts)
    return 1.0 / np.maximum(curvature[surface.used], 1e-9)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = face_normals(vertices, faces, unit=False)
    # per coordinate, a bincount over the corners in np.add.at's order (column 0's faces, then
    # 1's, then 2's): the same sums, bit for bit, 5x faster
    corners = np.asarray(faces).T.ravel()
    out = np.column_stack([np.bincount(corners, np.tile(n[:, c], 3), minlength=len(vertices)) for c in range(3)])
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(length > 0, length, 1.0)


def remesh_surface(
    vertices: np.ndarray, faces: np.ndarray, edge: float, facet_distance: float, *, keep: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing (Botsch and Kobbelt, gpytoolbox's C++ implementation: split, collapse,
    flip, tangential relaxation, projection onto the input) to triangles of edge ``edge``, then a
    uniform offset along the vertex normals that gives back the input's volume (the projected
    vertices lie on the surface, so every chord cuts a little in; at most ``facet_distance``).
    ``keep``: indices of input vertices that stay as they are (with the input's triangles between
    them), for parts thinner than the edge."""
    return _remesh(_Surface(vertices, faces), edge, facet_distance, keep=keep)


def _remesh(source, edge, facet_distance, *, keep=None):
    if keep is None or not len(keep):
        key = (edge, facet_distance)
        if key not in source.remeshes:
            source.remeshes[key] = _remesh_once(source, edge, facet_distance)
        return source.remeshes[key]
    return _remesh_once(source, edge, facet_distance, keep=keep)


def _remesh_once(source, edge, facet_distance, *, keep=None):
    vertices, faces = source.v, source.f
    v, f, simplified = vertices, faces, False
    fixed = np.zeros(0, dtype=np.int32)
    if keep is not None and len(keep):
        # the remesher keeps its first len(fixed) vertices: put them first
        order = np.concatenate([keep, np.setdiff1d(np.arange(len(vertices)), keep)])
        position = np.empty(len(vertices), dtype=np.int64)
        position[order] = np.arange(len(vertices))
        v, f, fixed = vertices[order], position[faces], np.arange(len(keep), dtype=np.int32)
    elif len(faces) > PRESIMPLIFY_FACTOR * source.area / (0.43 * edge * edge):
        # far finer than the target: a cheap error-bounded simplification first (tibia_l: remeshing
        # 59k triangles took 2.2 s, the 2.4k-triangle simplification 0.2 s)
        v, f = simplify_surface(vertices, faces, facet_distance * PRESIMPLIFY_DISTANCE)
        simplified = True
    u, g = _remesh_botsch(v, f, edge, fixed)
    if simplified and len(g) and min_triangle_angle(u, g) < REMESH_MIN_ANGLE_DEG:
        # the simplification can leave needles the remesher does not undo: a generated tendon's
        # wall (planar rows 2 mm apart) became 0.06-degree triangles on gastrocnemius_medial_head_l
        # after the pipeline, the remesh kept 0.3-degree ones, and HXT took 171 s for 50k tets
        # with 5137 dihedral angles below 10 degrees (min 0.18); from the input: 0.2 s, 15 degrees
        u, g = _remesh_botsch(vertices, faces, edge, fixed)
    if len(g) == 0:
        return u, g
    u, g, _ = remove_unused_vertices(u, g)
    offset = (source.volume - signed_volume(u, g)) / surface_area(u, g)
    return u + np.clip(offset, -facet_distance, facet_distance) * vertex_normals(u, g), g


def _remesh_botsch(vertices, faces, edge, fixed):
    from gpytoolbox_bindings import _remesh_botsch_cpp_impl

    u, g = _remesh_botsch_cpp_impl(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int32),
        REMESH_ITERATIONS,
        float(edge),
        fixed,
        np.zeros((0, 2), dtype=np.int32),
        True,
    )
    return np.asarray(u, dtype=np.float64), np.asarray(g, dtype=np.int64)


def min_triangle_angle(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The smallest interior angle of the triangles, in degrees."""
    return float(triangle_angles(vertices, faces).min())


def gmsh_unavailable() -> str | None:
    """``None`` if gmsh and the remesher load, else why not (one line)."""
    try:
        import_gmsh()
        import gpytoolbox_bindings  # noqa: F401
    except SinewError as err:
        return err.message
    except ImportError as err:
        return f"gpytoolbox: {err}"
    return None


_GMSH = None


def import_gmsh() -> types.ModuleType:
    """The ``gmsh`` module, with its shared library found where Blender put it.

    The gmsh wheel holds ``gmsh.py`` and, in ``gmsh-<version>.data/data/lib/``, the library
    (libgmsh.so.4.15, libgmsh.4.15.dylib, gmsh-4.15.dll). pip moves that folder to ``<prefix>/lib``,
    where gmsh.py looks; Blender's extension installer extracts the wheel as it is, so the library
    stays under ``site-packages/gmsh-<version>.data/data/lib/`` and gmsh.py, not finding it, would
    load nothing (Linux: every call fails; Windows: the import fails). When gmsh.py's own places
    hold no library, ``ctypes.util.find_library`` is answered with that path during the import."""
    global _GMSH
    if _GMSH is not None:
        return _GMSH
    import ctypes.util

    try:
        spec = importlib.util.find_spec("gmsh")
    except ValueError:  # sys.modules["gmsh"] is None: imports of it are blocked
        spec = None
    if spec is None or spec.origin is None:
        raise SinewError("the gmsh package is not installed", stage=STAGE)
    library = _gmsh_library(Path(spec.origin).parent)
    original = ctypes.util.find_library
    if library is not None:
        ctypes.util.find_library = lambda name: str(library) if "gmsh" in name else original(name)
    try:
        import gmsh
    except OSError as err:  # a system library it links to is missing (Linux: libGLU, libXft, ...)
        raise SinewError(f"gmsh's library does not load: {err}", stage=STAGE)
    finally:
        ctypes.util.find_library = original
    if not hasattr(gmsh, "lib") or gmsh.lib is None or not hasattr(gmsh.lib, "gmshInitialize"):
        raise SinewError("gmsh's library was not found next to gmsh.py", stage=STAGE)
    _GMSH = gmsh
    return gmsh


def _gmsh_library(site):
    """The gmsh shared library in a ``gmsh-*.data/data/lib`` folder of ``site``, or None."""
    patterns = {"win32": "gmsh-*.dll", "darwin": "libgmsh*.dylib"}
    pattern = patterns.get(sys.platform, "libgmsh.so*")
    for folder in sorted(site.glob("gmsh-*.data/data/lib"), reverse=True):
        found = sorted(folder.glob(pattern))
        if found:
            return found[0]
    return None


def _mesh_gmsh(surface, sizing, name):
    """``(nodes, tets, surface triangles meshed, edge length, refinement note, raw)`` of the
    :class:`_Surface`; ``raw``: the tets' signed volumes, dihedral angles and radius-edge ratios
    as measured here (None if not measured), so that the cleanup need not measure them again.

    The surface is remeshed to the edge of :func:`surface_edge_length`, then gmsh's HXT fills it
    (Delaunay refinement and optimisation, one thread: the objects run in parallel processes).
    Thin parts, in the order tried (the note in TetResult.refinement says what was done):

    1. a part thinner than the edge that the remesher shrank (input points far from the remeshed
       surface): the vertices around it of a remesh at half the edge, else the input's own
       (:func:`_local_refinements`), are kept as they are and the rest remeshed at the edge;
       when only a few (FAR_FRACTION) are off, a rounded corner, the plain remesh is a candidate;
    2. a remesh that still does not stand for the input (folded, cut through) or tets that do not
       keep the volume: remeshed at half the edge, up to THIN_REFINEMENTS times; tets with a
       dihedral angle below THIN_MIN_DIHEDRAL_DEG: Netgen's optimiser on them (the first time
       only, :func:`_optimised_by_netgen`), then half the edge once (SLIVER_HALVINGS), else the
       first (coarsest) mesh that kept the volume;
    3. the input surface as it is (clean and closed: gmsh fills its own triangles).
    """
    missing = gmsh_unavailable()
    if missing:
        raise SinewError(f"the gmsh backend is unavailable: {missing}", obj=name, stage=STAGE)
    gmsh = import_gmsh()
    vertices, faces = surface.v, surface.f
    edge, why = _edge_length(surface, sizing)
    interior = first_interior = max(edge, min(sizing.cell_size, sqrt(3.0) * sizing.facet_size))
    surface_volume = surface.volume
    notes = [] if why in ("cell size", "facet size", "facet distance") else [f"edge {edge:.2g} mm from thickness"]
    keep, source, refinements, halvings, best, optimised = None, surface, [], 0, None, False
    while True:
        v, f = _remesh(source, edge, sizing.facet_distance, keep=keep)
        problem, far = _remeshed_problem(v, f, surface, edge + sizing.facet_distance)
        off = f"{len(far)} input vertices farther than {edge + sizing.facet_distance:.2g} mm from the remesh"
        # a few far vertices are a rounded corner (a tendon's cut end): meshed, as a candidate
        few = len(far) <= FAR_FRACTION * len(vertices)
        if problem is None and (len(far) == 0 or (keep is None and few)):
            try:
                nodes, tets = _gmsh_volume(gmsh, v, f, interior)
            except Exception as err:  # noqa: BLE001 -- gmsh raises plain Exception with its last error
                problem = f"gmsh: {str(err)[:80]}"
            else:
                volumes = tet_volumes(nodes, tets)
                kept = abs(volumes).sum() / surface_volume if len(tets) else 0.0
                if len(tets) and abs(kept - 1.0) <= THIN_VOLUME_TOLERANCE:
                    raw = (volumes, *tet_element_quality(nodes, tets))
                    worst = float(np.nan_to_num(raw[1], nan=0.0).min())
                    # a remesh alone (near-equilateral triangles): its slivers are inside, which
                    # Netgen's swaps remove; kept input triangles make slivers it cannot (cartilage
                    # after the pipeline: 1.6 to 1.8 degrees, +2 s). Once per object: it costs
                    if worst < THIN_MIN_DIHEDRAL_DEG and keep is None and len(far) == 0 and not optimised:
                        optimised = True
                        better = _optimised_by_netgen(gmsh, v, f, interior, surface_volume, worst)
                        if better is not None:
                            was, (nodes, tets, raw, worst) = worst, better
                            note = f"slivers (min dihedral {was:.2g} degrees); Netgen's optimiser: {worst:.2g}"
                            notes.append(f"edge {edge:.2g} mm: {note}")
                    if worst >= THIN_MIN_DIHEDRAL_DEG and len(far) == 0:
                        return nodes, tets, len(f), edge, "; ".join(notes), raw
                    # kept input triangles of poor shape make slivers; a rounded corner is off by
                    # more than the facet distance: kept as candidates, the best angles win
                    if best is None:  # the coarsest: finer ones are taken only if they pass
                        best = (worst, nodes, tets, len(f), edge, len(notes), off if len(far) else "", raw)
                    problem = off if len(far) else f"slivers (min dihedral {worst:.2g} degrees)"
                else:
                    problem = f"{len(tets)} tets keeping {kept:.0%} of the volume"
        elif problem is None:
            problem = off
        if len(far) and keep is None:
            refinements = _local_refinements(surface, far, edge, sizing.facet_distance)
        if refinements:
            source, keep, kept = refinements.pop(0)
            notes.append(f"edge {edge:.2g} mm: {problem}; kept {kept} there")
            continue
        # halving the edge everywhere multiplies the tets by 8: once for slivers, more only when no
        # remesh gave a mesh keeping the volume (gastrocnemius_medial_head_l after the pipeline,
        # before remesh_surface caught the needles of its presimplification: slivers of 1.1 degrees,
        # 1.6 at half the edge, 12.5 at a quarter: 2.3M tets, 80 s)
        if halvings == THIN_REFINEMENTS or (best is not None and halvings >= SLIVER_HALVINGS):
            break
        notes.append(f"edge {edge:.2g} mm: {problem}; remeshed at {edge / 2:.2g} mm")
        edge, interior, keep, source, halvings = edge / 2.0, edge / 2.0, None, surface, halvings + 1
    if best is not None:
        worst, nodes, tets, count, edge, at, off, raw = best
        why = f"{off}, " if off else ""
        notes = notes[:at] + [f"used the remesh at {edge:.2g} mm ({why}min dihedral {worst:.2g} degrees)"]
        return nodes, tets, count, edge, "; ".join(notes), raw
    # the input surface itself is clean and closed: gmsh fills it as it is (its triangles, finer)
    notes.append(f"edge {edge:.2g} mm: {problem}; meshed the input surface as it is")
    try:
        nodes, tets = _gmsh_volume(gmsh, vertices, faces, first_interior)
    except Exception as err:  # noqa: BLE001 -- gmsh raises plain Exception with its last error
        raise SinewError(f"gmsh could not mesh it ({'; '.join(notes)}; gmsh: {str(err)[:80]})", obj=name, stage=STAGE)
    return nodes, tets, len(faces), 0.0, "; ".join(notes), None


def _optimised_by_netgen(gmsh, v, f, interior, surface_volume, worst):
    """``(nodes, tets, raw, min dihedral)`` of HXT's tets of ``(v, f)`` after Netgen's optimiser (edge and face
    swaps: the slivers HXT leaves inside go), if they keep the volume and their smallest dihedral
    angle is above ``worst``; else None. gastrocnemius_lateral_head_l on the whole leg: one 1.9
    degree sliver in 20.8k tets; Netgen: 15.6 degrees in 19.8k tets, +1.5 s; halving the edge, the
    next remedy, gave 13.7 degrees in 164k tets (the leg's other 62 objects have 1.04 M)."""
    try:
        nodes, tets = _gmsh_volume(gmsh, v, f, interior, netgen=True)
    except Exception:  # noqa: BLE001 -- gmsh raises plain Exception; HXT's tets are kept then
        return None
    volumes = tet_volumes(nodes, tets)
    if not len(tets) or abs(abs(volumes).sum() / surface_volume - 1.0) > THIN_VOLUME_TOLERANCE:
        return None
    raw = (volumes, *tet_element_quality(nodes, tets))
    smallest = float(np.nan_to_num(raw[1], nan=0.0).min())
    return (nodes, tets, raw, smallest) if smallest > worst else None


def _local_refinements(surface, far, edge, facet_distance):
    """Local refinements to try, in order, around the input vertices ``far`` that a remesh at
    ``edge`` left far off (a part thinner than the edge, shrunk): ``[(surface, indices of its
    vertices to keep, what they are)]``; the rest is remeshed from that surface at the edge.

    First a remesh at half the edge, if it stands for the whole input: its near-equilateral
    triangles are kept there. Then the input's own vertices and triangles: after Taubin smoothing
    these have angles down to 0.01 degrees and can make slivers (soleus_l after the pipeline, its
    tendon's 2.3 x 2 mm end: 4.2 degrees, then halving the edge everywhere gave 395k tets; from
    the half-edge remesh: 51k tets, 14.8 degrees), but they hold a plate thinner than half the
    edge, which the half-edge remesh meshes with slivers."""
    fine, vertices = edge / 2.0, surface.v
    u, g = _remesh(surface, fine, facet_distance)
    problem, fine_far = _remeshed_problem(u, g, surface, fine + facet_distance)
    refinements = []
    if problem is None and len(fine_far) == 0:
        keep = np.unique(np.concatenate(cKDTree(u).query_ball_point(vertices[far], 2.0 * edge)))
        refinements.append((_Surface(u, g), keep, f"the {len(keep)} vertices of a remesh at {fine:.2g} mm"))
    keep = np.unique(np.concatenate(cKDTree(vertices).query_ball_point(vertices[far], 2.0 * edge)))
    return refinements + [(surface, keep, f"the input's {len(keep)} vertices")]


def _remeshed_problem(v, f, surface, reach):
    """``(why the remeshed surface cannot be meshed or None, input vertices far from it)`` of a
    remesh of the input :class:`_Surface`.
    ``reach``: edge + facet distance, the farthest an input point may be from the nearest
    remeshed vertex on a faithful remesh (~0.6 edge + the facet distance)."""
    if len(f) == 0:
        return "remeshing left no triangles", np.zeros(0, dtype=np.int64)
    topo = topology(f)
    if not (topo.closed and topo.oriented):
        return "remeshed surface not closed", np.zeros(0, dtype=np.int64)
    # a part thinner than the edge can shrink to a sliver that still closes: input points then lie
    # far from every remeshed vertex
    tree = cKDTree(v)
    used, input_faces = surface.used, surface.f
    far_vertices = used[np.isinf(tree.query(surface.v[used], distance_upper_bound=reach)[0])]
    far_faces = np.isinf(tree.query(surface.centroids, distance_upper_bound=reach)[0])
    far = np.union1d(far_vertices, input_faces[far_faces].ravel())
    if topo.components != surface.topology.components:
        return "remeshing cut a thin part through or collapsed a shell", far
    from .self_intersections import find_self_intersections

    if len(find_self_intersections(v, f)):  # a part thinner than the edge folded onto itself
        return "remeshed surface intersects itself", far
    return None, far


def _gmsh_volume(gmsh, vertices, faces, max_edge, *, netgen=False):
    """gmsh HXT on the closed surface: one discrete surface per shell, one volume per outer shell
    with the shells nested in it as holes. ``(nodes, tets)`` (tets in any orientation)."""
    crash_here_if_injected("gmsh")
    label, groups = shell_nesting(vertices, faces)
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add("sinew")
        loops = {}
        for component in range(label.max() + 1):
            f = faces[label == component]
            used = np.unique(f)
            tag = gmsh.model.addDiscreteEntity(2)
            gmsh.model.mesh.addNodes(2, tag, used + 1, vertices[used].ravel())
            gmsh.model.mesh.addElementsByType(tag, 2, [], (f + 1).ravel())
            loops[component] = gmsh.model.geo.addSurfaceLoop([tag])
        for group in groups:
            gmsh.model.geo.addVolume([loops[c] for c in group])
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", float(max_edge))
        gmsh.option.setNumber("Mesh.Algorithm3D", 10)  # HXT: 5-10x faster than Delaunay here, better angles
        gmsh.model.mesh.generate(3)
        if netgen:  # Netgen's optimiser swaps edges and faces: it removes slivers HXT leaves
            gmsh.model.mesh.optimize("Netgen")
        tags, coords, _ = gmsh.model.mesh.getNodes()
        _, element_nodes = gmsh.model.mesh.getElementsByType(4)
    finally:
        gmsh.finalize()
    tags = np.asarray(tags, dtype=np.int64)
    index = np.full(int(tags.max()) + 1 if len(tags) else 1, -1, dtype=np.int64)
    index[tags] = np.arange(len(tags))
    tets = index[np.asarray(element_nodes, dtype=np.int64).reshape(-1, 4)]
    return np.asarray(coords, dtype=np.float64).reshape(-1, 3), tets


# --- CGAL Mesh_3 (optional) -----------------------------------------------------------------------


def _cgal_polyhedron(vertices, faces, tmp):
    from CGAL.CGAL_Polyhedron_3 import Polyhedron_3

    path = os.path.join(tmp, "surface.off")
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
        # one format call per block (np.savetxt formats row by row: 3x slower); repr round-trips
        fh.write(("%r %r %r\n" * len(vertices)) % tuple(np.asarray(vertices, dtype=np.float64).ravel().tolist()))
        fh.write(("3 %d %d %d\n" * len(faces)) % tuple(np.asarray(faces).ravel().tolist()))
    return Polyhedron_3(path)


def _mesh_cgal(poly, sizing, tmp):
    from CGAL import CGAL_Mesh_3 as mesh3

    domain = mesh3.Polyhedral_mesh_domain_3(poly)
    criteria = mesh3.Default_mesh_criteria()
    criteria.facet_angle(sizing.facet_angle).facet_size(sizing.facet_size)
    criteria.facet_distance(sizing.facet_distance)
    criteria.cell_radius_edge_ratio(sizing.cell_radius_edge).cell_size(sizing.cell_size)
    params = mesh3.Mesh_3_parameters()
    # CGAL's default sliver exudation runs until it cannot improve, with no time limit, and took
    # most of the meshing time on loaded machines; stopping once no dihedral is below 10 degrees
    # gives the same minimum on muscles (soleus_l: 12.0 vs 12.3 degrees, 0.6 s vs 2.9 s)
    params.set_exude(EXUDE_TIME_LIMIT_S, EXUDE_SLIVER_BOUND_DEG)
    params.set_perturb(PERTURB_TIME_LIMIT_S, sizing.perturb_bound)
    c3t3 = mesh3.make_mesh_3(domain, criteria, params)
    out = os.path.join(tmp, "volume.mesh")
    c3t3.output_to_medit(out)
    return read_medit(out)


def _mesh_cgal_shells(vertices, faces, sizing, tmp, name):
    """Mesh_3 on each outer shell (with the shells nested in it) separately, merged.

    Mesh_3 seeds its refinement from a few points found by shooting rays at the whole domain; on a
    surface of several disjoint shells it silently leaves shells without tets (two 8 mm spheres:
    one meshed, one empty), so each outer shell gets its own domain."""
    if not cgal_available():
        raise SinewError(
            "the cgal backend needs the optional package 'cgal' (no wheels for Python 3.13); use the gmsh backend",
            obj=name,
            stage=STAGE,
        )
    all_nodes, all_tets, offset = [], [], 0
    for group in shell_groups(vertices, faces):
        v, f, _ = remove_unused_vertices(vertices, faces[group])
        nodes, tets = _mesh_cgal(_cgal_polyhedron(v, f, tmp), sizing, tmp)
        all_nodes.append(nodes)
        all_tets.append(tets + offset)
        offset += len(nodes)
    return np.vstack(all_nodes), np.vstack(all_tets)


def shell_groups(vertices: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Face indices of each outer shell together with the shells that lie inside it."""
    label, groups = shell_nesting(vertices, faces)
    return [np.flatnonzero(np.isin(label, group)) for group in groups]


def shell_nesting(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, list[list[int]]]:
    """``(label (m,) component of each face, groups)``: one list of components per outer shell,
    the outer shell first, then the shells nested inside it (cavities, islands in them)."""
    n, label = face_components(faces)
    if n == 1:
        return label, [[0]]
    points = vertices[faces[np.unique(label, return_index=True)[1], 0]]
    container = np.full(n, -1)
    for j in range(n):
        inside = np.abs(winding_numbers(vertices, faces[label == j], points)) > 0.5
        inside[j] = False
        container[inside & (container < 0)] = j
    outer = np.flatnonzero(container < 0)
    while (container >= 0).any() and not np.isin(container[container >= 0], outer).all():
        nested = (container >= 0) & ~np.isin(container, outer)
        container[nested] = container[container[nested]]  # up to the outermost shell
    return label, [[int(k)] + np.flatnonzero(container == k).tolist() for k in outer]


def read_medit(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and (0-based) tets of a Medit ``.mesh`` file (the sections CGAL writes)."""
    text = Path(path).read_text()

    def section(keyword, width):
        m = re.search(rf"^\s*{keyword}\s+(\d+)\s*$", text, flags=re.M)
        if not m:
            return np.zeros((0, width))
        count = int(m.group(1))
        end = re.compile(r"^\s*[A-Za-z]", flags=re.M).search(text, m.end())
        body = text[m.end() : end.start() if end else len(text)]
        values = np.array(body.split(), dtype=np.float64)
        return values[: count * width].reshape(count, width)

    nodes = section("Vertices", 4)[:, :3]
    tets = section("Tetrahedra", 5)[:, :4].astype(np.int64) - 1
    return nodes, tets


# --- fTetWild -------------------------------------------------------------------------------------

TETWILD_EDGE_PER_CELL_SIZE = 1.2  # CGAL's cell size bounds circumradii; 1.2x as edge gives similar counts
TETWILD_STOP_ENERGY = 10.0
TETWILD_OPT_ITER = 80
_TETWILD_KEYS = {
    "edge_length_fac",
    "edge_length_abs",
    "optimize",
    "simplify",
    "epsilon",
    "stop_energy",
    "coarsen",
    "num_threads",
    "num_opt_iter",
    "loglevel",
    "disable_filtering",
    "presimplify",
}


def tetwild_parameters(vertices: np.ndarray, sizing: Sizing) -> dict[str, object]:
    """Default pytetwild settings for a sizing (see the module docstring for the measurements).

    ``presimplify`` (mm, 0 = off) is ours, not pytetwild's: the surface is first simplified with
    manifold3d within that distance, when manifold3d accepts it (holes and non-manifold edges make
    it refuse; then fTetWild gets the full surface and only its own, slower, simplification)."""
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) or 1.0
    return {
        "edge_length_abs": float(min(sizing.facet_size, TETWILD_EDGE_PER_CELL_SIZE * sizing.cell_size)),
        "epsilon": float(sizing.facet_distance / diag),
        "stop_energy": TETWILD_STOP_ENERGY,
        "num_opt_iter": TETWILD_OPT_ITER,
        "coarsen": True,
        "presimplify": float(sizing.facet_distance),
    }


def _mesh_tetwild(vertices, faces, sizing, options, name):
    import pytetwild

    unknown = set(options) - _TETWILD_KEYS
    if unknown:
        raise SinewError(f"unknown tetwild option(s): {', '.join(sorted(unknown))}", obj=name, stage=STAGE)
    params = tetwild_parameters(vertices, sizing)
    if "edge_length_fac" in options and "edge_length_abs" not in options:
        params.pop("edge_length_abs")
    params.update(options)
    tolerance = params.pop("presimplify")
    v, f = simplify_surface(vertices, faces, tolerance) if tolerance > 0 else (vertices, faces)
    # fTetWild writes its tracked surface (``__tracked_surface.stl``, a few MB) into the working
    # directory and pytetwild has no option for the path: the call runs in a folder of its own,
    # removed after it, so nothing lands where the user started Sinew (outside ``--out``). The
    # pipeline meshes in worker processes, where changing the directory touches no other thread.
    with tempfile.TemporaryDirectory(prefix="sinew_tetwild_") as scratch, contextlib.chdir(scratch):
        try:
            nodes, tets = pytetwild.tetrahedralize(v, f.astype(np.int32), quiet=True, **params)
        except (RuntimeError, ValueError, TypeError) as err:
            raise SinewError(f"fTetWild failed: {err}", obj=name, stage=STAGE)
    return np.asarray(nodes, dtype=np.float64), np.asarray(tets, dtype=np.int64), len(f)


def simplify_surface(vertices: np.ndarray, faces: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """manifold3d edge-collapse simplification within ``tolerance`` mm; the input unchanged when
    manifold3d rejects the surface (holes, non-manifold edges)."""
    import manifold3d

    mesh = manifold3d.Mesh(
        vert_properties=np.asarray(vertices, dtype=np.float32), tri_verts=np.asarray(faces, dtype=np.uint32)
    )
    solid = manifold3d.Manifold(mesh)
    if solid.status() != manifold3d.Error.NoError:
        return vertices, faces
    out = solid.simplify(tolerance).to_mesh()
    return (np.asarray(out.vert_properties)[:, :3].astype(np.float64), np.asarray(out.tri_verts).astype(np.int64))


# --- cleanup and quality --------------------------------------------------------------------------

# faces of tet (a, b, c, d) with outward normals when det[b-a, c-a, d-a] > 0
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of each tet (k,); positive when d lies on the side (b-a)x(c-a) points to."""
    p = np.asarray(nodes, dtype=np.float64)[np.asarray(tets, dtype=np.int64)]
    a = p[:, 0]
    return np.einsum("ij,ij->i", p[:, 1] - a, cross(p[:, 2] - a, p[:, 3] - a)) / 6.0


def face_neighbour_pairs(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pairs (p,2) of tets sharing a face, boundary (f,) flat indices 4*tet+local of faces used once)``."""
    face_pairs, boundary, _ = _face_pairs(tets)
    return face_pairs // 4, boundary


def _face_pairs(tets):
    """``(pairs (p,2) of flat face indices 4*tet+local of the same triangle, boundary (f,) faces
    used once, whether no triangle is used more than twice)``."""
    t = np.asarray(tets, dtype=np.int64)
    tri = np.sort(t[:, TET_FACES].reshape(-1, 3), axis=1)
    n = int(t.max()) + 1 if len(t) else 1
    if n < 2**21:  # one int64 key per face: one argsort instead of a three-column lexsort (3x faster)
        key = (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2]
        order = np.argsort(key, kind="stable")
        same = key[order[1:]] == key[order[:-1]]
    else:
        order = np.lexsort((tri[:, 2], tri[:, 1], tri[:, 0]))
        s = tri[order]
        same = (s[1:] == s[:-1]).all(axis=1)
    pair_starts = np.flatnonzero(same)
    pairs = np.column_stack([order[pair_starts], order[pair_starts + 1]])
    shared = np.zeros(len(tri), dtype=bool)
    shared[order[pair_starts]] = True
    shared[order[pair_starts + 1]] = True
    return pairs, np.flatnonzero(~shared), not (same[1:] & same[:-1]).any()


def tet_boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Outward-oriented boundary triangles ``(f, 3)`` of a positively oriented tet mesh."""
    t = np.asarray(tets, dtype=np.int64)
    _, boundary = face_neighbour_pairs(t)
    return t[:, TET_FACES].reshape(-1, 3)[boundary]


# Removing the tets at a pinched edge can pinch a neighbouring edge; a few rounds settle it.
MAX_PINCH_ROUNDS = 8


def _tets_at_pinched_edges(tets: np.ndarray, alive: np.ndarray, face_pairs=None) -> np.ndarray:
    """Alive tets holding a boundary edge shared by more than two boundary faces: two parts of the
    mesh that touch only along an edge, which leaves the boundary surface non-manifold.
    ``face_pairs``: :func:`_face_pairs` of all ``tets`` when no triangle is in more than two tets;
    then the alive tets' boundary is the faces without an alive partner (the same faces the pairs
    of the alive tets alone give, in another order: without a second sort)."""
    live = tets[alive]
    if not len(live):
        return np.zeros(len(tets), dtype=bool)
    if face_pairs is None:
        _, boundary = face_neighbour_pairs(live)
        faces = live[:, TET_FACES].reshape(-1, 3)[boundary]
    else:
        partnered = np.zeros(4 * len(tets), dtype=bool)
        partnered[face_pairs[:, 0]] = alive[face_pairs[:, 1] // 4]
        partnered[face_pairs[:, 1]] = alive[face_pairs[:, 0] // 4]
        faces = tets[:, TET_FACES].reshape(-1, 3)[np.repeat(alive, 4) & ~partnered]
    edges, inv = unique_edges(faces)
    bad = edges[np.bincount(inv, minlength=len(edges)) > 2]
    if not len(bad):
        return np.zeros(len(tets), dtype=bool)
    n = int(tets.max()) + 1
    bad_keys = bad.min(axis=1) * n + bad.max(axis=1)
    a, b = tets[:, TET_EDGES[:, 0]], tets[:, TET_EDGES[:, 1]]
    keys = np.minimum(a, b) * n + np.maximum(a, b)
    return alive & np.isin(keys, bad_keys).any(axis=1)


def clean_tets(
    nodes: np.ndarray,
    tets: np.ndarray,
    *,
    min_piece_fraction: float = MIN_PIECE_FRACTION,
    volumes: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """Orient, drop loose tets, tets where parts touch only along an edge, and small pieces; drop
    unused nodes. ``volumes``: :func:`tet_volumes` of the input when the caller has them already.

    Returns ``(nodes, tets, reoriented, loose_removed, pieces_removed)``.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.array(tets, dtype=np.int64)
    vol = tet_volumes(nodes, tets) if volumes is None else volumes
    negative = vol < 0
    tets[negative] = tets[negative][:, [1, 0, 2, 3]]
    vol = np.abs(vol)
    # a swap of two vertices keeps each tet's triangles: the pairs are those of the input's tets
    face_pairs, _, at_most_two = _face_pairs(tets)
    pairs = face_pairs // 4
    alive = np.ones(len(tets), dtype=bool)
    for _ in range(MAX_PINCH_ROUNDS):
        while True:
            live_pairs = pairs[alive[pairs[:, 0]] & alive[pairs[:, 1]]]
            degree = np.bincount(live_pairs.ravel(), minlength=len(tets))
            loose = alive & (degree < 2)
            if not loose.any():
                break
            alive &= ~loose
        pinched = _tets_at_pinched_edges(tets, alive, face_pairs if at_most_two else None)
        if not pinched.any():
            break
        alive &= ~pinched
    loose_removed = int(len(tets) - alive.sum())
    pieces_removed = 0
    if alive.any():
        graph = sp.coo_matrix(
            (np.ones(len(live_pairs)), (live_pairs[:, 0], live_pairs[:, 1])), shape=(len(tets), len(tets))
        )
        n_comp, label = connected_components(graph, directed=False)
        comp_volume = np.bincount(label[alive], weights=vol[alive], minlength=n_comp)
        present = np.bincount(label[alive], minlength=n_comp) > 0
        big = comp_volume >= min_piece_fraction * comp_volume.max()
        pieces_removed = int((present & ~big).sum())
        alive &= big[label]
    tets = tets[alive]
    used = np.unique(tets)
    remap = np.full(len(nodes), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return nodes[used], remap[tets], int(negative.sum()), loose_removed, pieces_removed


def tet_element_quality(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tet: (min dihedral angle in degrees, circumradius / shortest edge), any orientation.

    radius-edge is CGAL's criterion (0.61 for a regular tet); a flat tet has ratio inf."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    a = nodes[tets[:, 0]]
    u, v, w = nodes[tets[:, 1]] - a, nodes[tets[:, 2]] - a, nodes[tets[:, 3]] - a
    # g_k is det * grad(barycentric k): the face opposite vertex k has outward normal -g_k
    g1, g2, g3 = cross(v, w), cross(w, u), cross(u, v)
    g = (-(g1 + g2 + g3), g1, g2, g3)
    norm = [np.sqrt(np.einsum("ij,ij->i", x, x)) for x in g]
    cos_max = np.full(len(tets), -1.0)
    for i in range(4):
        for j in range(i + 1, 4):
            with np.errstate(divide="ignore", invalid="ignore"):
                c = -np.einsum("ij,ij->i", g[i], g[j]) / (norm[i] * norm[j])
            cos_max = np.fmax(cos_max, c)
    dihedral = np.degrees(np.arccos(np.clip(cos_max, -1.0, 1.0)))
    det = np.einsum("ij,ij->i", u, g1)
    uu, vv, ww = (np.einsum("ij,ij->i", x, x) for x in (u, v, w))
    num = uu[:, None] * g1 + vv[:, None] * g2 + ww[:, None] * g3
    shortest2 = np.minimum.reduce([uu, vv, ww] + [np.einsum("ij,ij->i", x, x) for x in (v - u, w - u, w - v)])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.sqrt(np.einsum("ij,ij->i", num, num) / shortest2) / np.abs(2.0 * det)
    ratio[det == 0] = np.inf
    return dihedral, ratio


def tet_quality(nodes: np.ndarray, tets: np.ndarray) -> dict[str, float | int]:
    """``{min_dihedral_deg, max_radius_edge, inverted, volume_mm3}`` of a tet mesh;
    inverted = tets with signed volume <= 0."""
    if len(tets) == 0:
        return {"min_dihedral_deg": 0.0, "max_radius_edge": 0.0, "inverted": 0, "volume_mm3": 0.0}
    return _quality(tet_volumes(nodes, tets), *tet_element_quality(nodes, tets))


def _quality(volume, dihedral, ratio):
    return {
        "min_dihedral_deg": float(np.nan_to_num(dihedral, nan=0.0).min()),
        "max_radius_edge": float(np.nan_to_num(ratio, nan=np.inf).max()),
        "inverted": int((volume <= 0).sum()),
        "volume_mm3": float(volume.sum()),
    }


# --- isolation in a worker process ---------------------------------------------------------------

#: estimated tets above this refuse the object before meshing (parameter tet_max_count)
MAX_TETS = defaults()["tet_max_count"]
#: gmsh's tets at edge a per volume a^3 / (6 sqrt 2) of a regular tet of that edge (its tets are
#: larger than regular ones: measured 0.51-0.55 on spheres of radius 12-20 mm at edges of 3-5 mm)
TETS_PER_REGULAR_TET = 0.55
#: the tets' volume over the surface's: outside these bounds the mesh is wrong, not coarse (gmsh
#: keeps 99.6-100 %, CGAL 92-99.6 %); fTetWild meshes surfaces whose own volume is unreliable
#: (self-intersections count twice), so only a collapse or a blow-up fails there
TET_VOLUME_BOUNDS = {"gmsh": (0.75, 1.25), "cgal": (0.75, 1.25), "tetwild": (0.5, 2.0)}
_SIZING_FIELD = {"facet size": "facet_size", "cell size": "cell_size", "facet distance": "facet_distance"}


def expected_tets(vertices: np.ndarray, faces: np.ndarray, sizing: Sizing) -> tuple[float, float, str]:
    """``(tets, edge mm, what bounds the edge)``: about how many tets the sizing gives this closed
    surface: its volume over the volume of a tet of the gmsh edge (:func:`surface_edge_length`)."""
    return _expected_tets(_Surface(vertices, faces), sizing)


def _expected_tets(surface, sizing):
    edge, why = _edge_length(surface, sizing)
    volume = abs(surface.volume)
    return TETS_PER_REGULAR_TET * volume / (edge**3 / (6.0 * sqrt(2.0))), edge, why


def check_mesh_input(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    sizing: Sizing,
    max_tets: int = MAX_TETS,
    sizing_prefix: str | None = None,
    name: str | None = None,
) -> None:
    """Refuse, with one line, what would crash or swamp a native mesher: coordinates that are not
    finite or beyond 1e6 mm (1e30 kept tetmesh running forever, 1e39 crashed CGAL), fewer than four
    distinct vertices or no enclosed volume (all-duplicate vertices crashed CGAL), and sizings that
    would make more than ``max_tets`` tets (the smallest sizes grew a worker to 14 GB)."""
    v, f = as_surface(vertices, faces, name=name, stage=STAGE)
    _check_mesh_input(_Surface(v, f), sizing=sizing, max_tets=max_tets, sizing_prefix=sizing_prefix, name=name)


def _check_mesh_input(surface, *, sizing, max_tets, sizing_prefix, name):
    from .dataset import MAX_COORDINATE_MM

    v = surface.v
    reach = float(np.abs(v).max())
    if reach >= MAX_COORDINATE_MM:
        raise SinewError(
            f"coordinates reach {reach:.3g} mm, beyond the {MAX_COORDINATE_MM:.0e} mm a body can "
            "span: check the surface's units",
            obj=name,
            stage=STAGE,
        )
    used = v[surface.used]
    distinct = _distinct_rows(used, 4)
    if distinct < 4:
        raise SinewError(
            f"the surface has {distinct} distinct vertex position(s): it encloses no volume", obj=name, stage=STAGE
        )
    extent = float(np.ptp(used, axis=0).max())
    volume = abs(surface.volume)
    if volume <= 1e-9 * extent**3:
        raise SinewError(
            f"the surface encloses no volume ({volume:.3g} mm^3 in a box of {extent:.3g} mm)", obj=name, stage=STAGE
        )
    if max_tets:
        tets, edge, why = _expected_tets(surface, sizing)
        if tets > max_tets:
            field_name = _SIZING_FIELD.get(why)
            prefix = f"{sizing_prefix}_" if sizing_prefix else ""
            change = (
                f"raise {prefix}{field_name}"
                if field_name
                else "the object is thinner than the sizing (its mean thickness sets the edge)"
            )
            raise SinewError(
                f"the sizing would make about {tets:.3g} tets ({volume:.4g} mm^3 at a {edge:.3g} mm "
                f"edge, set by the {why}), more than tet_max_count = {int(max_tets)}: {change}, "
                "or raise tet_max_count",
                obj=name,
                stage=STAGE,
            )


def _distinct_rows(points, enough):
    """How many distinct rows ``points`` has, counted only up to ``enough`` (then ``enough``): a
    pass per distinct row found instead of sorting every row (np.unique(axis=0): 1 s on a leg)."""
    found, rest = 0, points
    while len(rest) and found < enough:
        found += 1
        rest = rest[(rest != rest[0]).any(axis=1)]
    return found


def check_tet_output(
    nodes: np.ndarray,
    tets: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    backend: str,
    *,
    name: str | None = None,
) -> None:
    """The stage's own output check: no inverted tet, and the tets hold the surface's volume
    within :data:`TET_VOLUME_BOUNDS`; otherwise the object fails by name instead of being ``ok``."""
    _check_tet_output(nodes, tets, abs(signed_volume(vertices, faces)), backend, name)


def _check_tet_output(nodes, tets, surface_volume, backend, name):
    volumes = tet_volumes(nodes, tets)
    inverted = int((volumes <= 0).sum())
    if inverted:
        raise SinewError(f"{backend} left {inverted} inverted tets; the mesh is not passed on", obj=name, stage=STAGE)
    tet_volume = float(volumes.sum())
    low, high = TET_VOLUME_BOUNDS.get(backend, TET_VOLUME_BOUNDS["tetwild"])
    if not low * surface_volume <= tet_volume <= high * surface_volume:
        raise SinewError(
            f"the tets hold {tet_volume:.4g} mm^3, the surface {surface_volume:.4g} mm^3 "
            f"({100 * tet_volume / surface_volume:.0f} %, outside {100 * low:.0f}-{100 * high:.0f} %): "
            f"{backend} made a wrong mesh; try another tet_backend",
            obj=name,
            stage=STAGE,
        )


def tetrahedralize_in_subprocess(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    sizing: Sizing = MUSCLE_SIZING,
    backend: str = "auto",
    tetwild_options: dict | None = None,
    min_piece_fraction: float = MIN_PIECE_FRACTION,
    name: str | None = None,
    timeout: float | None = None,
    memory_limit_mb: float | None = None,
    cancel: threading.Event | None = None,
    worker: Worker | None = None,
    max_tets: int = MAX_TETS,
    sizing_prefix: str | None = None,
    free_of_self_intersections: bool = False,
) -> tuple[np.ndarray, np.ndarray, TetResult]:
    """:func:`tetrahedralize` in another Python process (``worker``, or a fresh one,
    :mod:`core.workers`): a native crash, ``timeout`` (seconds), ``memory_limit_mb`` or ``cancel``
    (a ``threading.Event``, set from another thread) ends the worker and raises
    :class:`SinewError` instead of killing the caller (Blender). The input is checked first
    (:func:`check_mesh_input`; ``sizing_prefix``: ``muscle``/``bone``, for the parameter names),
    the output last (:func:`check_tet_output`), both in the worker before and after meshing, on
    the measures the mesher needs too (the input's volume and edge length, computed once).
    With ``auto``, a native crash of gmsh (or CGAL) is followed by fTetWild in a new worker."""
    from .workers import WorkerCrash, call_in_subprocess

    if not isinstance(sizing, Sizing):
        raise SinewError("sizing must be a core.tetmesh.Sizing", obj=name, stage=STAGE)

    def mesh_with(chosen):
        return call_in_subprocess(
            _checked_tetrahedralize,
            stage=STAGE,
            timeout=timeout,
            memory_limit_mb=memory_limit_mb,
            cancel=cancel,
            name=name,
            worker=worker,
            doing=f"tetrahedralizing {len(faces)} triangles (backend {chosen})",
            vertices=np.asarray(vertices),
            faces=np.asarray(faces),
            sizing=sizing,
            backend=chosen,
            tetwild_options=tetwild_options,
            min_piece_fraction=min_piece_fraction,
            max_tets=max_tets,
            sizing_prefix=sizing_prefix,
            free_of_self_intersections=free_of_self_intersections,
        )

    try:
        nodes, tets, result = mesh_with(backend)
    except WorkerCrash as crash:
        # a native fault of gmsh (or CGAL) on this surface; fTetWild is another library: with
        # 'auto' it gets the object in a new worker, and the reason says why
        if backend != "auto" or _auto_choice(surface_problem(vertices, faces))[0] == "tetwild":
            raise
        nodes, tets, result = mesh_with("tetwild")
        result = replace(result, reason=f"auto: the clean-surface mesher crashed ({crash.signal_name}): fTetWild")
    return nodes, tets, result


def _checked_tetrahedralize(vertices, faces, *, max_tets, sizing_prefix, name=None, **options):
    """:func:`check_mesh_input`, :func:`tetrahedralize` and :func:`check_tet_output` on one
    :class:`_Surface` (in the worker)."""
    start = time.perf_counter()
    v, f = as_surface(vertices, faces, name=name, stage=STAGE)
    surface = _Surface(v, f)
    _check_mesh_input(surface, sizing=options["sizing"], max_tets=max_tets, sizing_prefix=sizing_prefix, name=name)
    nodes, tets, result = _tetrahedralize(surface, start=start, name=name, **options)
    _check_tet_output(nodes, tets, abs(surface.volume), result.backend, name)
    return nodes, tets, result
