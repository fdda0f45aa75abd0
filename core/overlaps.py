"""Stage: remove overlaps between objects by boolean subtraction (paper 3.6, Appendix B).

Objects are processed in order (soft tissue first, bones last; each group by descending
volume). From each object the raw offset (by ``offset`` mm, 1 mm in the paper) of every later
object whose bounding box can touch it is subtracted, so an earlier object ends up at least
about ``offset`` away from every later one and later objects are never changed by earlier ones.
The booleans are manifold3d's (in double precision); where manifold3d rejects an input (holes,
misoriented or non-manifold edges) the subtraction falls back, as the paper does, to the
region-growing subtraction of the self-intersection stage, or is recorded as failed.

An object that no subtraction changed is returned as the very same arrays (vertex order kept,
attachment indices valid). A changed object comes back as manifold3d's output: closed and
oriented, but with a new vertex order, so callers turn attachments into hulls first.
"""

import copy
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import manifold3d as m3
import numpy as np

from .errors import SinewError
from .mesh import as_surface, index_in, signed_volume, vertex_normals, winding_numbers
from .parameters import BY_NAME
from .self_intersections import clean_as_stored, clean_degenerate, subtract_by_region_growing
from .self_intersections.records import DEFAULT as SELF_INTERSECTION_DEFAULT
from .workers import job_size

STAGE = "overlaps"
OFFSET_MM = BY_NAME["overlap_offset"].default
#: pieces of a cut object smaller than this are boolean slivers, not anatomy: dropped, counted
MIN_PIECE_VOLUME_MM3 = 1.0
#: an intersection volume at or below this counts as none (manifold3d works in doubles; its own
#: tolerance on these meshes is ~1e-9 mm, so a real overlap is many orders above this)
VOLUME_TOLERANCE_MM3 = 1e-6
#: the cleaned result may differ from the boolean's volume by this fraction, more is a wrong solid
CHECK_TOLERANCE = 0.02


def raw_offset(vertices: np.ndarray, faces: np.ndarray, distance: float) -> np.ndarray:
    """Every vertex moved by ``distance`` along its vertex normal (the paper's raw offset)."""
    v, f = as_surface(vertices, faces, stage=STAGE)
    return v + float(distance) * vertex_normals(v, f)


def processing_order(objects: Sequence[tuple[str, str, float]]) -> list[str]:
    """Names in processing order from ``(name, role, volume)`` triples.

    Soft tissue (every role but bone) first, bones last, each by descending volume: the first
    object processed loses most, and bones, segmented most reliably, are never cut.
    """
    indexed = list(enumerate(objects))
    indexed.sort(key=lambda item: (item[1][1] == "bone", -float(item[1][2]), item[0]))
    return [obj[0] for _, obj in indexed]


@dataclass
class OverlapPair:
    a: str  # the object cut
    b: str  # the later object whose offset was subtracted
    volume_before_mm3: float  # volume of (original a) ∩ b; None when manifold3d rejects a or b
    volume_after_mm3: float  # volume of (a after this subtraction) ∩ b; None if not measurable
    removed_mm3: float  # volume a lost in this subtraction
    method: str  # "manifold3d" | "region_growing" | "failed"
    error: str = None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass
class OverlapObject:
    name: str
    role: str
    order: int
    status: str  # "unchanged" | "cut" | "pieces" | "removed" | "failed"
    volume_before_mm3: float
    volume_after_mm3: float
    pieces: int = 1  # pieces kept (all in one surface)
    cavities: int = 0  # shells inside a kept piece (a later object enclosed by this one)
    dropped_pieces: int = 0  # slivers below MIN_PIECE_VOLUME_MM3
    dropped_volume_mm3: float = 0.0
    crossings_cleaned: int = 0  # crossing sliver pairs the boolean left, removed afterwards
    # the cut surface returned, as stored, is free of crossings (checked around the cut of an
    # input known to be free of them: ``inputs_clean``)
    clean_as_stored: bool = False
    error: str = None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass
class OverlapResult:
    offset_mm: float
    order: list
    pairs: list = field(default_factory=list)  # [OverlapPair], one per subtraction run
    objects: dict = field(default_factory=dict)  # name -> OverlapObject
    pairs_considered: int = 0
    pairs_skipped_bbox: int = 0

    @property
    def subtractions(self) -> int:
        return len(self.pairs)

    @property
    def failures(self) -> list[OverlapPair]:
        return [p for p in self.pairs if p.method == "failed"]

    @property
    def max_volume_after_mm3(self) -> float:
        after = [p.volume_after_mm3 for p in self.pairs if p.volume_after_mm3 is not None]
        return max(after, default=0.0)

    def as_dict(self) -> dict[str, object]:
        return {
            "offset_mm": self.offset_mm,
            "order": list(self.order),
            "pairs_considered": self.pairs_considered,
            "pairs_skipped_bbox": self.pairs_skipped_bbox,
            "subtractions": self.subtractions,
            "failures": len(self.failures),
            "max_volume_after_mm3": self.max_volume_after_mm3,
            "pairs": [p.as_dict() for p in self.pairs],
            "objects": {k: o.as_dict() for k, o in self.objects.items()},
        }


def _manifold(v, f):
    """manifold3d solid in double precision, or ``(None, status name)`` if it rejects the mesh."""
    solid = m3.Manifold(
        m3.Mesh64(
            vert_properties=np.ascontiguousarray(v, dtype=np.float64),
            tri_verts=np.ascontiguousarray(f, dtype=np.uint32),
        )
    )
    status = solid.status()
    if status != m3.Error.NoError:
        return None, status.name
    return solid, None


def _arrays(solid):
    mesh = solid.to_mesh64()
    return (
        np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3].copy(),
        np.asarray(mesh.tri_verts, dtype=np.int64).copy(),
    )


def _boxes_touch(box_a, box_b):
    return bool(np.all(box_a[0] <= box_b[1]) and np.all(box_b[0] <= box_a[1]))


def _box(v):
    if len(v) == 0:  # a removed object: its box touches nothing
        return np.array([[np.inf] * 3, [-np.inf] * 3])
    return np.stack([v.min(axis=0), v.max(axis=0)])


class _Solid:
    """One object as arrays plus (when manifold3d accepts them) its manifold3d solid. A boolean's
    result stays a solid; its arrays are made only when asked for (the next subtraction needs
    none). Set anew, never changed in place: ``copy.copy`` keeps a version."""

    def __init__(self, v, f):
        self.set_arrays(v, f)

    @classmethod
    def raw_offset_of(cls, b: "_Solid", distance: float) -> "_Solid":
        """b's raw offset; from b's solid by moving its vertices (manifold3d's ``warp_batch``), which
        is half the work of building a new solid, else from b's arrays."""
        if b.solid is None:
            return cls(raw_offset(b.v, b.f, distance), b.f)
        v, f = b.v_solid_order
        moved = v + float(distance) * vertex_normals(v, f)
        out = cls.__new__(cls)
        out.set_solid(b.solid.warp_batch(lambda _: moved))
        if out.solid.status() != m3.Error.NoError:
            out.set_arrays(raw_offset(b.v, b.f, distance), b.f)
        return out

    @property
    def volume(self) -> float:
        return self.solid.volume() if self.solid is not None else signed_volume(self.v, self.f)

    @property
    def empty(self) -> bool:
        return self.solid.is_empty() if self.solid is not None else len(self.f) == 0

    @property
    def v(self) -> np.ndarray:
        if self._v is None:
            self._v, self._f = _arrays(self.solid)
        return self._v

    @property
    def f(self) -> np.ndarray:
        if self._f is None:
            self._v, self._f = _arrays(self.solid)
        return self._f

    @property
    def v_solid_order(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices, faces)`` as the solid numbers them."""
        return _arrays(self.solid) if self._from_arrays else (self.v, self.f)

    def set_solid(self, solid: m3.Manifold) -> None:
        self.solid, self.rejected, self._v, self._f, self._from_arrays = solid, None, None, None, False
        self.box = (
            _box(np.zeros((0, 3)))
            if solid.is_empty()
            else np.array(solid.bounding_box(), dtype=np.float64).reshape(2, 3)
        )

    def set_arrays(self, v: np.ndarray, f: np.ndarray) -> None:
        self._v, self._f, self._from_arrays = v, f, True
        self.solid, self.rejected = _manifold(v, f)
        self.box = _box(v)


def _intersection_volume(x, y):
    if x is None or y is None:
        return None
    vol = (x ^ y).volume()
    return 0.0 if vol <= VOLUME_TOLERANCE_MM3 else float(vol)


def _within(b, b_offset):
    """Whether solid b lies within its offset (nothing of b outside it)."""
    if b.solid is None or b_offset.solid is None:
        return False
    return (b.solid - b_offset.solid).volume() <= VOLUME_TOLERANCE_MM3


def _fallback(a, b_offset):
    """Region-growing subtraction (paper 3.6) when manifold3d rejected one of the inputs."""
    try:
        # holes are the usual reason manifold3d refused; the fallback closes them (paper 3.6)
        v, f, _ = subtract_by_region_growing(a.v, a.f, b_offset.v, b_offset.f, close_holes=True)
    except SinewError as err:
        return None, f"region-growing subtraction failed: {err.message}"
    return (v, f), None


def remove_overlaps(
    surfaces: dict[str, tuple[np.ndarray, np.ndarray]],
    roles: dict[str, str],
    *,
    offset: float = OFFSET_MM,
    min_piece_volume: float = MIN_PIECE_VOLUME_MM3,
    run_each: Callable[[Callable, list[dict]], list] | None = None,
    stored_as: dict[str, tuple[np.ndarray, float]] | None = None,
    inputs_clean: frozenset[str] = frozenset(),
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], OverlapResult]:
    """Subtract later objects' offsets from earlier ones; returns ``(new_surfaces, OverlapResult)``.

    ``surfaces``: name -> (vertices, faces); ``roles``: name -> role. ``new_surfaces`` has every
    object that still has volume (a removed one is only in the result, status ``"removed"``).

    An earlier object depends only on the later objects' originals, so the objects' subtractions
    (:func:`subtract_later`, on plain data) can run in any order or at once: ``run_each(function,
    jobs) -> results in the jobs' order`` runs them (the Blender stage passes worker processes);
    None runs them here one after another.

    A cut surface comes back as it will be stored (:func:`core.mesh.as_stored`; ``stored_as``:
    name -> ``(matrix, mm per unit)`` of its object, else float32 millimetres), the crossings that
    appear only once stored removed. ``inputs_clean``: the objects whose input is known to be free
    of crossings; their cut is then checked around the cut only (``clean_as_stored``).
    """
    missing = sorted(set(surfaces) - set(roles))
    if missing:
        raise SinewError(f"no role given for {', '.join(missing)}", stage=STAGE)
    if not offset >= 0:
        raise SinewError(f"the offset must be >= 0 mm, got {offset}", stage=STAGE)
    arrays = {name: as_surface(v, f, name=name, stage=STAGE) for name, (v, f) in surfaces.items()}
    order = processing_order([(name, roles[name], signed_volume(v, f)) for name, (v, f) in arrays.items()])
    result = OverlapResult(offset_mm=float(offset), order=order)
    boxes = {name: _box(v) for name, (v, _) in arrays.items()}
    run_id = uuid.uuid4().hex
    jobs = []
    for i, name_a in enumerate(order):
        later = order[i + 1 :]
        # the offset moves no vertex further than ``offset``: a later object whose grown box misses
        # this one cannot touch it, and is not even sent along
        near = [b for b in later if _boxes_touch(boxes[name_a], boxes[b] + [[-offset], [offset]])]
        result.pairs_considered += len(later)
        result.pairs_skipped_bbox += len(later) - len(near)
        jobs.append(
            {
                "run": run_id,
                "name": name_a,
                "role": roles[name_a],
                "index": i,
                "vertices": arrays[name_a][0],
                "faces": arrays[name_a][1],
                "later": [(b, *arrays[b]) for b in near],
                "offset": float(offset),
                "min_piece_volume": float(min_piece_volume),
                "stored_as": (stored_as or {}).get(name_a),
                "input_clean": name_a in inputs_clean,
            }
        )
    if run_each is None:
        try:
            outputs = [subtract_later(job) for job in jobs]
        finally:
            release_cache()
    else:
        outputs = run_each(subtract_later, jobs)
    new_surfaces = {}
    for job, (surface, record, pairs, skipped) in zip(jobs, outputs):
        result.objects[job["name"]] = OverlapObject(**record)
        result.pairs += [OverlapPair(**p) for p in pairs]
        result.pairs_skipped_bbox += skipped
        if surface is not None:
            new_surfaces[job["name"]] = surface
    for name in arrays:
        if result.objects[name].status == "unchanged":
            new_surfaces[name] = arrays[name]
    return {name: new_surfaces[name] for name in arrays if name in new_surfaces}, result


def job_groups(jobs: list[dict], count: int) -> list[list[int]]:
    """The indices of :func:`remove_overlaps`'s jobs in ``count`` groups of about equal work
    (:func:`core.workers.job_size`), cut along the longest axis of the scene, each largest first:
    one group per worker process (:func:`core.workers.run_queued`). A process builds the solids of
    every later object its jobs meet, once per run: neighbours in one process share them. Whole
    left leg, 2 workers: in size order each built 62 and 59 of the 62 solids, by position 50 and
    42 (the workers' CPU 6 % lower, four runs each)."""
    if not jobs:
        return [[] for _ in range(count)]
    size = [job_size(job) for job in jobs]
    boxes = np.array([_box(job["vertices"]) for job in jobs])
    axis = int(np.argmax(boxes[:, 1].max(axis=0) - boxes[:, 0].min(axis=0)))
    centre = boxes[:, :, axis].mean(axis=1)
    groups, done, total = [[] for _ in range(count)], 0, max(sum(size), 1)
    for k in np.argsort(centre, kind="stable"):
        groups[min(int(done * count / total), count - 1)].append(int(k))
        done += size[k]
    return [sorted(group, key=lambda k: -size[k]) for group in groups]


#: solids of later objects (originals and offsets), shared by every earlier object that meets
#: them: built once per run and process (``run`` of the job), released by :func:`release_cache`
_SOLIDS = {"run": None, "solids": {}}


def _later_solid(run, key, make):
    if _SOLIDS["run"] != run:
        _SOLIDS.update(run=run, solids={})
    solids = _SOLIDS["solids"]
    if key not in solids:
        solids[key] = make()
    return solids[key]


def release_cache() -> None:
    """Drop the solids kept for a run (worker processes outlive a stage)."""
    _SOLIDS.update(run=None, solids={})


def subtract_later(job: dict) -> tuple[tuple[np.ndarray, np.ndarray] | None, dict, list[dict], int]:
    """One object's part of :func:`remove_overlaps`, on plain data so that it can run in a worker
    process. ``job``: ``run`` (an id), ``name``, ``role``, ``index`` (in the processing order),
    ``vertices``, ``faces``, ``later`` (``[(name, vertices, faces)]``, originals, in processing
    order), ``offset``, ``min_piece_volume``, ``stored_as``, ``input_clean`` (see
    :func:`remove_overlaps`). Returns ``(new (vertices, faces) or None if unchanged
    or removed, OverlapObject dict, [OverlapPair dict], pairs skipped by their boxes)``."""
    name_a, offset, run = job["name"], job["offset"], job["run"]
    # this object's original is also a later object of the earlier ones: built once per process
    original = _later_solid(run, (name_a, None), lambda: _Solid(job["vertices"], job["faces"]))
    original_a = original.solid
    a = copy.copy(original)
    volume_before = a.volume
    # regrown: cut by the region-growing fallback, no longer within the original for certain
    changed, regrown, pairs, skipped = False, False, [], 0
    for name_b, v_b, f_b in job["later"]:
        if a.empty:  # an earlier subtraction removed it completely: nothing left to cut
            break
        b = _later_solid(run, (name_b, None), lambda: _Solid(v_b, f_b))
        b_offset = _later_solid(run, (name_b, offset), lambda: _Solid.raw_offset_of(b, offset))
        if not _boxes_touch(a.box, b_offset.box):
            skipped += 1
            continue
        # a cut by b's offset keeps nothing of b when b lies within its offset (as it does but where
        # the raw offset folds): then no boolean per pair is needed for the volume after
        within = _later_solid(run, (name_b, offset, "within"), lambda: _within(b, b_offset))
        if a.solid is not None and b_offset.solid is not None:
            # most pairs whose boxes meet do not: an intersection with the original tells (its
            # result is the overlap, small: a fifth of a subtraction's time on the whole leg, where
            # 268 of 391 pairs miss), and a cut of a part of the original would leave a as it is
            if not regrown and (original_a ^ b_offset.solid).is_empty():
                before = 0.0 if within else _intersection_volume(original_a, b.solid)
                after = 0.0 if within else _intersection_volume(a.solid, b.solid)
                pairs.append(OverlapPair(name_a, name_b, before, after, 0.0, "manifold3d"))
                continue
            cut = a.solid - b_offset.solid
            removed = a.solid.volume() - cut.volume()
            untouched = cut.num_tri() == a.solid.num_tri() and removed <= VOLUME_TOLERANCE_MM3
            # a still whole and missed by b's offset, which holds b: it misses b too, no boolean needed
            before = 0.0 if untouched and within and not changed else _intersection_volume(original_a, b.solid)
            if not untouched:
                a.set_solid(cut)
                changed = True
            after = 0.0 if within else _intersection_volume(a.solid, b.solid)
            pairs.append(OverlapPair(name_a, name_b, before, after, max(float(removed), 0.0), "manifold3d"))
            continue
        before = _intersection_volume(original_a, b.solid)
        rejected = (
            f"manifold3d rejects {name_a} ({a.rejected})"
            if a.solid is None
            else f"manifold3d rejects the offset of {name_b} ({b_offset.rejected})"
        )
        volume_a = a.volume
        out, problem = _fallback(a, b_offset)
        if out is None:
            pairs.append(OverlapPair(name_a, name_b, before, None, 0.0, "failed", f"{rejected}; {problem}"))
            continue
        a.set_arrays(*out)
        changed = regrown = True
        pairs.append(
            OverlapPair(
                name_a,
                name_b,
                before,
                _intersection_volume(a.solid, b.solid),
                max(float(volume_a - a.volume), 0.0),
                "region_growing",
                None if a.solid is not None else f"{rejected}; the result is not measurable with manifold3d",
            )
        )
    record = _finish(
        name_a,
        job["role"],
        job["index"],
        a,
        volume_before,
        changed,
        job["min_piece_volume"],
        any(p.method == "failed" for p in pairs),
    )
    surface = None if record.status in ("unchanged", "removed") else (a.v, a.f)
    if record.status in ("cut", "pieces"):
        boolean_volume = record.volume_after_mm3
        surface = _clean_cut(a, job, record)
        _check_volume(record, boolean_volume)
    return surface, record.as_dict(), [p.as_dict() for p in pairs], skipped


def failed_job(job: dict, error: str) -> tuple[None, dict, list[dict], int]:
    """What :func:`subtract_later` returns for a job that could not run (its worker crashed or
    hit a limit): the object fails with ``error``, unchanged, and the others go on."""
    volume = float(signed_volume(job["vertices"], job["faces"]))
    record = OverlapObject(
        name=job["name"],
        role=job["role"],
        order=job["index"],
        status="failed",
        volume_before_mm3=volume,
        volume_after_mm3=volume,
        error=error,
    )
    return None, record.as_dict(), [], 0


def _canonical(v, f):
    """The boolean's surface numbered by its geometry: vertices in coordinate order, each face from
    its lowest vertex (the same orientation), faces in order. manifold3d's numbering of a result
    depends on what its solids went through before (a worker that built an object's solid as a
    later one of an earlier job numbers the cut differently), and the cleanup and the tet mesher
    follow the numbering: without this, two runs of a subject gave different tets."""
    # by x alone, then the runs of equal x by (x, y, z): the order of a lexsort of all three at a
    # quarter of its time (ties in x are a few in 10^4)
    order = np.argsort(v[:, 0], kind="stable")
    x = v[order, 0]
    tie = np.flatnonzero(x[1:] == x[:-1])
    if len(tie):
        in_run = np.zeros(len(v), dtype=bool)
        in_run[tie] = in_run[tie + 1] = True
        run = order[in_run]
        order[in_run] = run[np.lexsort((v[run, 2], v[run, 1], v[run, 0]))]
    rank = np.empty(len(v), dtype=np.int64)
    rank[order] = np.arange(len(v))
    f = rank[f]
    f = np.take_along_axis(f, (np.argmin(f, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    n = len(v)
    if n < 2**21:  # each face as one int64 key: one sort instead of three
        return v[order], f[np.argsort((f[:, 0] * n + f[:, 1]) * n + f[:, 2], kind="stable")]
    return v[order], f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]


def _clean_cut(a, job, record):
    """Booleans leave needle slivers (edges of 1e-4 mm) along the cut, some crossing each other and
    more that cross once the coordinates are stored in float32. The degenerate-triangle cleanup of
    stage 3.5 runs on the vertices the cut made (the others are bit-identical to the input), then
    the crossings are removed on the coordinates as stored (:func:`clean_as_stored`: the input's
    faces are not checked against each other), so the tet mesher gets a clean surface. Returns the
    surface, its volume in ``record``."""
    v, f = _canonical(a.v, a.f)
    stored_as = job.get("stored_as") or (None, 1.0)
    try:
        made = index_in(v, job["vertices"]) < 0  # the others are the input's, bit for bit
        v, f, _ = clean_degenerate(
            v,
            f,
            SELF_INTERSECTION_DEFAULT["degenerate_min_edge"],
            SELF_INTERSECTION_DEFAULT["degenerate_min_angle"],
            region=made,
        )
        v, f, crossings, clean = clean_as_stored(v, f, job["vertices"], job["faces"], *stored_as)
    except SinewError as err:
        record.error = f"cleanup after the boolean failed: {err.message}"
        return _canonical(a.v, a.f)
    record.crossings_cleaned += int(crossings)
    record.clean_as_stored = bool(clean and job.get("input_clean"))
    record.volume_after_mm3 = float(signed_volume(v, f))  # the cleanup moves vertices: measure what is returned
    return v, f


def _check_volume(record, boolean_volume):
    """The stage's own output check: a subtraction never adds volume, and the returned surface
    holds what the boolean left (the cleanup only moves sliver vertices): otherwise the object fails
    by name instead of passing on a wrong solid as ``ok``."""
    after, before = record.volume_after_mm3, record.volume_before_mm3
    if after > before * (1 + 1e-6) + VOLUME_TOLERANCE_MM3:
        problem = f"grew from {before:.6g} to {after:.6g} mm^3"
    elif abs(after - boolean_volume) > CHECK_TOLERANCE * max(abs(boolean_volume), 1.0):
        problem = f"the returned surface holds {after:.6g} mm^3, the boolean left {boolean_volume:.6g} mm^3"
    else:
        return
    record.status = "failed"
    record.error = f"the result fails its volume check ({problem}); the surface is not passed on"


def _finish(name, role, order, a, volume_before, changed, min_piece_volume, failed):
    """Status of one object after all its subtractions; splits off slivers of a cut object.

    manifold3d's ``decompose`` gives every shell as its own solid, a cavity (a bone's offset
    subtracted from inside a muscle) as one of negative volume: a cavity goes with the piece that
    encloses it (kept or dropped with it), never on its own, else the muscle would come back solid."""
    record = OverlapObject(
        name=name,
        role=role,
        order=order,
        status="unchanged",
        volume_before_mm3=float(volume_before),
        volume_after_mm3=float(volume_before),
    )
    if failed:
        record.status = "failed"
        record.error = "a subtraction could not run; see the pairs"
    if not changed:
        return record
    if a.solid is None:  # a region-growing result manifold3d cannot split; keep it as it is
        record.status = record.status if failed else "cut"
        record.volume_after_mm3 = float(a.volume)
        return record
    pieces = a.solid.decompose()
    volumes = np.array([p.volume() for p in pieces])
    owner = _enclosing_pieces(pieces, volumes)
    net = volumes.copy()
    np.add.at(net, owner[volumes < 0], volumes[volumes < 0])  # each outer piece less its cavities
    keep_outer = (volumes >= 0) & (net >= min_piece_volume)
    keep = np.where(volumes >= 0, keep_outer, keep_outer[np.maximum(owner, 0)] & (owner >= 0))
    record.pieces = int(keep_outer.sum())
    record.cavities = int((keep & (volumes < 0)).sum())
    record.dropped_pieces = int(((volumes >= 0) & ~keep_outer).sum())
    record.dropped_volume_mm3 = float(net[(volumes >= 0) & ~keep_outer].sum())
    record.volume_after_mm3 = float(volumes[keep].sum())
    if not keep_outer.any():
        record.status = "removed"
        return record
    if not keep.all():
        a.set_solid(m3.Manifold.compose([p for p, k in zip(pieces, keep) if k]))
    if not failed:
        record.status = "pieces" if record.pieces > 1 else "cut"
    return record


def _enclosing_pieces(pieces, volumes):
    """For each cavity (negative volume) the index of the smallest outer piece around it (-1: none,
    which a valid solid never has); -1 for the outer pieces themselves."""
    owner = np.full(len(pieces), -1)
    outers = [i for i in np.argsort(volumes) if volumes[i] >= 0]  # smallest first: the innermost
    if len(outers) == len(pieces):
        return owner
    arrays = {i: _arrays(pieces[i]) for i in outers}
    for j in np.flatnonzero(volumes < 0):
        point = _arrays(pieces[j])[0][:1]
        for i in outers:
            if abs(winding_numbers(*arrays[i], point)[0]) > 0.5:
                owner[j] = i
                break
    return owner
