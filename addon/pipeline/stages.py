"""Each pipeline stage on Blender objects: read arrays, call ``core``, write back.

A stage is one :class:`Stage` record in :data:`STAGES` (at the end of this module): its name,
label and icon, its core function, the adapters between the scene and that function, its expected
time and its parameters. The operators, the sidebar panel, the batch run and ``--stages`` iterate
over :data:`STAGES`; adding a stage is adding a core module, its adapters here and one record.

Operators and the batch run both call these, so both take the same path. Every stage works
in two phases: ``compute`` runs ``core`` on all objects without touching the scene and
collects one :class:`Outcome` (or a one-line failure) per object; ``Outcome.apply`` then
writes into the scene. An operator applies nothing unless every object succeeded, so a
failing stage leaves the scene as it was; the batch run applies what succeeded.

Attachments and tendons survive topology changes as hull objects (paper 3.8): a stage that
changes an object's topology first makes sure the object's vertex groups have hulls, and
afterwards re-derives the groups from the hulls on the new surface.
"""

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import connected_components

from ...core import hulls as core_hulls
from ...core import overlaps as core_overlaps
from ...core import repair as core_repair
from ...core import self_intersections as core_self_intersections
from ...core import smooth as core_smooth
from ...core import tendons as core_tendons
from ...core import tetmesh as core_tetmesh
from ...core import workers as core_workers
from ...core.errors import SinewError
from ...core.parameters import PARAMETERS
from ...core.mesh import vertex_adjacency_matrix
from ..adapters import appearance
from ..adapters.meshdata import (
    ATTACHMENT_PREFIX,
    CUT_PREFIX,
    TENDON_GROUP,
    apply_modifiers,
    collection,
    keep_original,
    new_mesh_object,
    read_mesh,
    set_vertex_group,
    stored_frame,
    vertex_groups,
    write_coordinates,
    write_mesh,
)
from ..adapters.scene_import import superior_of
from ..preferences import mesher_for

MIN_HULL_VERTICES = 4


@dataclass(frozen=True)
class Stage:
    """One pipeline stage, defined once. It runs in one of three ways:

    - in worker processes (``job``, ``outcome``; the operator runs in the background): ``job``
      reads the scene into plain data on the main thread, ``run`` calls ``core_function`` in a
      worker (default :func:`run_in_worker`), ``outcome`` turns the result into an :class:`Outcome`;
    - per object in Blender's process (``per_object``: ``(obj, scene, params) -> Outcome``);
    - on all objects at once (``group``: ``(run, objects, scene, params, *, workers, processes)``
      filling the :class:`StageRun`).
    """

    name: str  # --stages, report.json, Parameter.stage, the error lines
    label: str  # the operator's label (and the button's)
    panel_label: str  # the sidebar panel's title
    icon: str  # the panel button's icon
    operator: str  # sinew.<operator>, class SINEW_OT_<operator>
    description: str  # the operator's tooltip: what it does, with the paper's section
    core_function: Callable  # the core function that does the stage's work
    job: Callable = None  # (obj, scene, params) -> plain-data job, main thread
    run: Callable = None  # (stage, job, cancel, worker) -> output; None: run_in_worker
    outcome: Callable = None  # (obj, scene, job, output) -> Outcome, main thread
    per_object: Callable = None  # (obj, scene, params) -> Outcome
    group: Callable = None  # (run, objects, scene, params, *, workers, processes) -> None
    doing: str = None  # what a worker is doing, for a crash's or a timeout's line
    # seconds per input triangle on one core of this project's 2-core machine, from
    # bench_pipeline.py on vhf_lower_leg_l (about linear in the triangle count, bench_scaling.py)
    seconds_per_face: float = None
    # instead: (triangles per object, params, workers) -> seconds, the core's own estimate
    estimate: Callable = None
    applies: Callable = None  # (obj, scene) -> whether the batch runs the stage on obj; None: all
    not_applicable: str = None  # why the operator is greyed out when it applies to no selected object
    needs_role: bool = False  # its objects need a role (it picks the sizing or the order)
    summary: Callable = None  # (record) -> one line of the panel's report
    # the core function takes ``progress(fraction)`` and reports how far one object is (the
    # batch's lines and Blender's progress show it; only with the default ``run``)
    reports_progress: bool = False

    @property
    def parameters(self):
        """The rows of the parameter table (core.parameters) that belong to this stage."""
        return tuple(p for p in PARAMETERS if p.stage == self.name)

    @property
    def in_workers(self):
        return self.job is not None

    def applies_to(self, obj, scene):
        return self.applies is None or bool(self.applies(obj, scene))

    def expected_seconds(self, objects, params, workers=1):
        """A rough duration on ``objects`` in ``workers`` processes, told to the user before big
        runs (None: unknown)."""
        faces = [len(o.data.polygons) for o in objects if o.type == "MESH"]
        if self.estimate is not None:
            return self.estimate(faces, params, workers)
        return None if self.seconds_per_face is None else self.seconds_per_face * sum(faces)

    def run_job(self, job, cancel=None, worker=None, progress=None):
        """The job's output; ``progress(fraction)`` hears how far it is when the stage reports it."""
        if self.run is not None:
            return self.run(self, job, cancel, worker)
        return run_in_worker(self, job, cancel, worker, progress if self.reports_progress else None)


def run_in_worker(stage, job, cancel=None, worker=None, progress=None):
    """A worker stage's default run: ``stage.core_function(vertices, faces, **job["options"])`` in
    a worker process (a native crash cannot take Blender down; a cancelled one changes nothing).
    ``progress``: the core function reports its fraction done to it."""
    return core_workers.call_in_subprocess(
        stage.core_function,
        name=job["name"],
        stage=stage.name,
        cancel=cancel,
        worker=worker,
        doing=stage.doing,
        progress=progress,
        **job["limits"],
        vertices=job["vertices"],
        faces=job["faces"],
        **job["options"],
    )


@dataclass
class Outcome:
    obj: object
    record: dict
    write: object = None  # callable() -> None that changes the scene; None: nothing to change
    warnings: list = field(default_factory=list)
    changes_surface: bool = True  # False: the stage only adds objects (hulls, tet meshes)

    def apply(self, scene, stage):
        if self.write is None:
            return
        if scene.sinew.keep_originals and self.changes_surface and self.obj.sinew.kind == "surface":
            keep_original(self.obj, scene, stage)
        if self.changes_surface:  # the result was made from the evaluated mesh: apply, do not stack
            applied = apply_modifiers(self.obj)
            if applied:
                self.warnings.append(f"modifiers applied and removed (the stage read them): {', '.join(applied)}")
                self.record["modifiers_applied"] = applied
        self.write()


@dataclass
class StageRun:
    stage: str
    outcomes: list = field(default_factory=list)
    failures: dict = field(default_factory=dict)  # object name -> one-line message
    extra: dict = field(default_factory=dict)  # stage-wide results (e.g. overlap pairs)
    seconds: float = 0.0

    def records(self):
        return {o.obj.name: o.record for o in self.outcomes}

    def warnings(self):
        return [f"{o.obj.name}: {w}" for o in self.outcomes for w in o.warnings]


def stage_of(stage):
    """The :class:`Stage` record of a stage name (or the record itself)."""
    return STAGE_BY_NAME[stage] if isinstance(stage, str) else stage


def compute(stage, objects, scene, params, *, progress=None, workers=1, processes=None):
    """Run one stage (a name or a :class:`Stage`) on the objects; never raises for one object's
    bad input.

    ``workers``: worker processes for the stages that run in them; ``processes``: see
    :class:`WorkerTask`. ``progress(done, n, running=None, work=None)``: ``done`` of ``n`` objects
    finished; for a stage in workers also ``running`` (``{name: fraction done}`` of the objects in
    the workers) and ``work`` (the fraction of the stage's work done, by object size), every half
    second."""
    stage = stage_of(stage)
    start = time.perf_counter()
    if stage.in_workers:
        run = run_in_workers(stage, objects, scene, params, workers=workers, processes=processes, progress=progress)
        run.seconds = time.perf_counter() - start
        return run
    run = StageRun(stage.name)
    if stage.group is not None:
        stage.group(run, objects, scene, params, workers=workers, processes=processes)
    else:
        for i, obj in enumerate(objects):
            try:
                run.outcomes.append(stage.per_object(obj, scene, params))
            except SinewError as err:
                run.failures[obj.name] = str(err.with_context(obj=obj.name, stage=stage.name))
            if progress:
                progress(i + 1, len(objects))
    run.seconds = time.perf_counter() - start
    return run


# --- hulls: attachment / tendon regions as geometry -----------------------------------------

HULL_KINDS = ("attachment_hull", "tendon_hull", "cut_hull")


def _hull_key(h):
    if h.sinew.kind == "attachment_hull":
        return ATTACHMENT_PREFIX + h.sinew.bone
    if h.sinew.kind == "cut_hull":
        return h.get("sinew_region", CUT_PREFIX)
    return TENDON_GROUP


def hull_objects(obj, scene):
    """Hull objects of a surface: ``[(group key, hull object)]``."""
    return [(_hull_key(h), h) for h in scene.objects if h.sinew.kind in HULL_KINDS and h.sinew.muscle == obj.name]


def hull_arrays(obj, scene):
    """``{key: [(hv, hf), ...]}`` in world millimetres, from the object's hull objects."""
    out = {}
    for key, h in hull_objects(obj, scene):
        hv, hf, _ = read_mesh(h, scene)
        out.setdefault(key, []).append((hv, hf))
    return out


def group_hulls(vertices, faces, groups, grow):
    """One grown convex hull per edge-connected patch of each group (``{key: [(hv, hf)]}``).

    A group can hold several patches (two contact areas on one bone, a manifest tendon and a
    generated one); one hull around all of them would swallow the muscle between them.
    Patches of fewer than MIN_HULL_VERTICES vertices are too small to bound a region: skipped.
    """
    adjacency = vertex_adjacency_matrix(faces, len(vertices))
    out, skipped = {}, 0
    for key, idx in groups.items():
        if len(idx) == 0:
            continue
        _, labels = connected_components(adjacency[idx][:, idx], directed=False)
        sizes = np.bincount(labels)
        for label in np.flatnonzero(sizes >= MIN_HULL_VERTICES):
            out.setdefault(key, []).append(core_hulls.region_hull(vertices, idx[labels == label], grow=grow))
        skipped += int((sizes < MIN_HULL_VERTICES).sum())
    return out, skipped


def _hull_writer(obj, scene, hulls, *, replace, generated=False):
    """Callable creating hull objects (parented to ``obj``); ``replace``: drop its old hulls first;
    ``generated``: the tendon hulls are of a generated tendon (its own colour)."""

    def write():
        import bpy

        if replace:
            for _, h in hull_objects(obj, scene):
                bpy.data.objects.remove(h)
        coll = obj.users_collection[0] if obj.users_collection else scene.collection
        for key, regions in hulls.items():
            for hv, hf in regions:
                is_attachment = key.startswith(ATTACHMENT_PREFIX)
                kind = (
                    "attachment_hull" if is_attachment else "cut_hull" if key.startswith(CUT_PREFIX) else "tendon_hull"
                )
                h = new_mesh_object(f"{obj.name} {key}", scene, hv, hf, coll)
                h.sinew.kind = kind
                h.sinew.role = "none"
                h.sinew.muscle = obj.name
                h.sinew.bone = key[len(ATTACHMENT_PREFIX) :] if is_attachment else ""
                h["sinew_kind"], h["sinew_muscle"], h["sinew_bone"] = kind, obj.name, h.sinew.bone
                if kind == "cut_hull":
                    h["sinew_region"] = key
                if kind == "tendon_hull" and generated:
                    h["sinew_generated"] = True
                appearance.assign(h, "generated_tendon_hull" if h.get("sinew_generated") else kind)
                h.display_type = "SOLID"
                h.show_wire = True
                world = h.matrix_world.copy()
                h.parent = obj
                h.matrix_world = world  # keep it in place under the muscle's transform

    return write


def hulls(obj, scene, params):
    vertices, faces, _ = read_mesh(obj, scene)
    groups = vertex_groups(obj)
    made, skipped = group_hulls(vertices, faces, groups, params["hull_grow"])
    record = {
        "groups": {k: int(len(v)) for k, v in groups.items()},
        "hulls": {k: len(v) for k, v in made.items()},
        "patches_too_small": skipped,
    }
    warnings = [f"{skipped} patch(es) of fewer than {MIN_HULL_VERTICES} vertices got no hull"] if skipped else []
    return Outcome(
        obj, record, _hull_writer(obj, scene, made, replace=True) if groups else None, warnings, changes_surface=False
    )


def _existing_or_new_hulls(obj, scene, vertices, faces, params):
    """Hulls to re-derive groups from after a topology change, and a writer for new ones."""
    existing = hull_arrays(obj, scene)
    groups = {k: v for k, v in vertex_groups(obj).items() if k not in existing}
    made, _ = group_hulls(vertices, faces, groups, params["hull_grow"])
    merged = dict(existing)
    for key, regions in made.items():
        merged.setdefault(key, []).extend(regions)
    return merged, (_hull_writer(obj, scene, made, replace=False) if made else None)


def _rederive_groups(obj, vertices, hulls_by_key):
    for key, regions in hulls_by_key.items():
        inside = np.zeros(len(vertices), dtype=bool)
        for hv, hf in regions:
            inside |= core_hulls.points_inside(hv, hf, vertices)
        set_vertex_group(obj, key, np.flatnonzero(inside))


def colour_tendon_faces(obj, scene, vertices, faces, generated_faces=None):
    """Colour the faces inside the object's tendon hulls as in preview.png: those of a generated
    tendon's hull in its own colour, the others as existing tendon (the regions the FE model's
    tendon node sets come from). ``generated_faces``: the generated tendon's faces as the tendon
    stage made them, instead of its hull's."""
    inside = {key: np.zeros(len(vertices), dtype=bool) for key in appearance.REGION_KEYS}
    for key, h in hull_objects(obj, scene):
        if key == TENDON_GROUP:
            hv, hf, _ = read_mesh(h, scene)
            inside["generated_tendon" if h.get("sinew_generated") else "tendon"] |= core_hulls.points_inside(
                hv, hf, vertices
            )
    regions = {k: appearance.faces_within(faces, m) for k, m in inside.items()}
    if generated_faces is not None:
        regions["generated_tendon"] = np.asarray(generated_faces, dtype=np.int64)
        regions["tendon"] = np.setdiff1d(regions["tendon"], regions["generated_tendon"])
    appearance.set_region_materials(obj, regions)


#: fingerprints of surfaces (vertices as read back from the scene, faces) found free of
#: self-intersections in this session: the output step's recheck of a surface the overlap stage's
#: writer checked as stored is a look-up (find_self_intersections of the same arrays gives the same)
_FOUND_CLEAN = set()


def _fingerprint(vertices, faces):
    digest = hashlib.blake2b(digest_size=16)
    for a in (np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64)):
        digest.update(str(a.shape).encode())
        digest.update(a.data)
    return digest.hexdigest()


def _note_clean(key):
    if len(_FOUND_CLEAN) > 100000:  # a long session: forget, the check only takes longer
        _FOUND_CLEAN.clear()
    _FOUND_CLEAN.add(key)


def known_clean(vertices, faces):
    """Whether this surface (these bits) was found free of self-intersections in this session."""
    return _fingerprint(vertices, faces) in _FOUND_CLEAN


def self_intersection_count(vertices, faces):
    """``len(find_self_intersections(vertices, faces))``; 0 at once for a surface found free of them
    before (in this session)."""
    key = _fingerprint(vertices, faces)
    if key in _FOUND_CLEAN:
        return 0
    count = len(core_self_intersections.find_self_intersections(vertices, faces))
    if count == 0:
        _note_clean(key)
    return count


def _topology_writer(
    obj, scene, vertices, faces, hulls_by_key, new_hulls_writer, after=None, stored_clean=False, checked=False
):
    """``checked``: the worker found ``(vertices, faces)`` free of crossings as the scene will store
    them (``core.mesh.as_stored`` with :func:`stored_frame`); once the stored bits are those, the
    surface is known clean and not checked again. ``stored_clean``: otherwise the stored surface is
    checked, and crossings that appeared once stored are removed on its coordinates (at most 3
    rounds; the scene stores float32 in its own units, and slivers a boolean left can cross then)."""

    def write():
        if new_hulls_writer:
            new_hulls_writer()
        v = vertices
        write_mesh(obj, scene, v, faces)
        if checked or stored_clean:
            stored_v, stored_f, _ = read_mesh(obj, scene)
            if checked and np.array_equal(stored_v, vertices) and np.array_equal(stored_f, faces):
                _note_clean(_fingerprint(stored_v, stored_f))
            elif stored_clean:
                for _ in range(3):
                    if not self_intersection_count(stored_v, stored_f):
                        break
                    v, f, _ = core_self_intersections.remove_self_intersections(
                        stored_v, stored_f, min_piece_volume=0.0
                    )
                    write_mesh(obj, scene, v, f)
                    stored_v, stored_f, _ = read_mesh(obj, scene)
        _rederive_groups(obj, v, hulls_by_key)
        if TENDON_GROUP in hulls_by_key:
            colour_tendon_faces(obj, scene, *read_mesh(obj, scene)[:2])
        if after:
            after()

    return write


# --- the stages ---------------------------------------------------------------------------

#: the smoothing stage's own work per triangle, in the yardstick's units (core.smooth.expected_seconds):
#: starting the workers, reading each surface from the scene, sending it to a worker and writing it
#: back. Fitted on batch runs with the yardstick as measured in each (1.2-1.8e-8 s): the whole leg's
#: 63 surfaces, 1.03 M triangles, in 2 workers 3.2-4.1 s; soleus_l cut to 455k triangles 2.7-3.3 s
#: and to 1.8 M 11.2-12.0 s, each in one worker
SMOOTH_STAGE_PRODUCTS = 160


def smooth_job(obj, scene, params):
    vertices, faces, triangulated = read_mesh(obj, scene)
    # the rims of an open surface (a cut of the scan's field of view) stay where the scan ended:
    # with neighbours on one side only, smoothing would pull them into the solid and bend the cut
    rims = core_repair.boundary_vertices(faces)
    return {
        "name": obj.name,
        "vertices": vertices,
        "faces": faces,
        "triangulated": triangulated,
        "options": {
            "lam": params["smooth_lambda"],
            "mu": params["smooth_mu"],
            "iterations": params["smooth_iterations"],
            "keep_volume": params["smooth_keep_volume"],
            "volume_warning_percent": params["smooth_volume_warning"],
            "max_volume_change_percent": params["smooth_max_volume_change"],
            "max_volume_growth_percent": params["smooth_max_volume_growth"],
            **({"fixed": rims} if len(rims) else {}),
        },
        "limits": core_workers.limits_from_parameters(params),
    }


def smooth_outcome(obj, scene, job, output):
    new_vertices, result = output
    record = result.as_dict()
    record["triangulated_polygons"] = job["triangulated"]
    warnings = [record["warning"]] if record["warning"] else []
    return Outcome(obj, record, lambda: write_coordinates(obj, scene, new_vertices), warnings)


def tendon_target(obj, scene):
    return scene.sinew.tendon_target or obj.sinew.tendon_towards


def tendon_job(obj, scene, params):
    """The muscle, the foot bone's top and the parameters; ``above``: the target bone lies above the
    muscle, so there is nothing to grow down to and no worker is started."""
    target = tendon_target(obj, scene)
    if not target:
        raise SinewError("no bone to grow a tendon to: set 'Missing Tendon To' on the object or the panel's Foot Bone")
    bone = scene.objects.get(target)
    if bone is None or bone.type != "MESH":
        raise SinewError(f"tendon target bone {target!r} is not in the scene")
    superior = superior_of(scene)
    bone_vertices, _, _ = read_mesh(bone, scene)
    vertices, faces, _ = read_mesh(obj, scene)
    bone_low, muscle_low = float((bone_vertices @ superior).min()), float((vertices @ superior).min())
    return {
        "name": obj.name,
        "target": target,
        "vertices": vertices,
        "faces": faces,
        "params": params,
        "above": bone_low > muscle_low,
        "gap_to_bone_mm": muscle_low - bone_low,
        "options": {
            "foot_top_height": core_tendons.foot_top(bone_vertices, superior),
            "superior": superior,
            "theta_deg": params["tendon_theta"],
            "row_spacing": params["tendon_row_spacing"],
            "end_scale": params["tendon_end_scale"],
            "min_end_width": params["tendon_min_end_width"],
            "smooth_iterations": params["tendon_smooth_iterations"],
            "repair_options": _repair_options(params),
        },
        "limits": core_workers.limits_from_parameters(params),
    }


def _repair_options(params):
    """Options of core.repair.repair_surface from the parameters (stage 4's, used by stage 3 too)."""
    return {
        "close_holes": params["close_holes"],
        "cut_flatness": params["cut_flatness"],
        "cut_min_area": params["cut_min_area"],
        "min_piece_volume": params["min_piece_volume"],
    }


def run_tendon_job(stage, job, cancel=None, worker=None):
    """Nothing to run where the target bone lies above the muscle (``job["above"]``)."""
    return None if job["above"] else run_in_worker(stage, job, cancel, worker)


def tendon_outcome(obj, scene, job, output):
    target = job["target"]
    if output is None:  # the muscle goes on without a tendon
        record = {"status": "target_above", "target": target, "gap_to_bone_mm": job["gap_to_bone_mm"]}
        return Outcome(
            obj,
            record,
            None,
            [
                f"tendon target bone {target!r} lies above the muscle "
                f"(superior is {scene.sinew.superior}); no tendon generated"
            ],
        )
    new_v, new_f, result, repaired = output
    repair = repaired.as_dict() if repaired is not None else None
    cuts = cut_hulls(cut_rims(repaired), job["params"]["hull_grow"])
    record = result.as_dict()
    record["target"] = target
    warnings = []
    if repair:  # the open or non-manifold muscle was repaired first (as stage 4 would)
        record["repair"] = repair
        warnings = list(repair["report"])
    elif result.status != "generated":
        return Outcome(
            obj, record, None, [f"already reaches {target} (gap {result.gap_to_bone_mm:.1f} mm); no tendon generated"]
        )
    vertices, faces, params = job["vertices"], job["faces"], job["params"]
    hulls_by_key, new_hulls = _existing_or_new_hulls(obj, scene, vertices, faces, params)
    hulls_by_key, cut_writer = _with_cuts(obj, scene, hulls_by_key, cuts)
    if result.status != "generated":
        warnings.append(f"already reaches {target} (gap {result.gap_to_bone_mm:.1f} mm); no tendon generated")

        def write_repaired_hulls():
            if new_hulls:
                new_hulls()
            if cut_writer:
                cut_writer()

        return Outcome(
            obj, record, _topology_writer(obj, scene, new_v, new_f, hulls_by_key, write_repaired_hulls), warnings
        )
    grow = params["hull_grow"]
    generated = {
        TENDON_GROUP: [core_hulls.region_hull(new_v, result.tendon_vertices, grow=grow)],
        ATTACHMENT_PREFIX + target: [core_hulls.region_hull(new_v, result.foot_attachment_vertices, grow=grow)],
    }
    for key, regions in generated.items():
        hulls_by_key.setdefault(key, []).extend(regions)
    generated_writer = _hull_writer(obj, scene, generated, replace=False, generated=True)

    def mark_tendon_faces():
        colour_tendon_faces(obj, scene, *read_mesh(obj, scene)[:2], generated_faces=result.tendon_faces)
        obj["sinew_tendon_length_mm"] = result.length_mm
        obj["sinew_tendon_gap_mm"] = result.gap_to_bone_mm
        obj["sinew_tendon_target"] = target

    def write_new_hulls():
        if new_hulls:
            new_hulls()
        if cut_writer:
            cut_writer()
        generated_writer()

    return Outcome(
        obj,
        record,
        _topology_writer(obj, scene, new_v, new_f, hulls_by_key, write_new_hulls, after=mark_tendon_faces),
        warnings,
    )


def self_intersections_job(obj, scene, params):
    vertices, faces, _ = read_mesh(obj, scene)
    return {
        "name": obj.name,
        "vertices": vertices,
        "faces": faces,
        "params": params,
        "options": {
            "min_edge": params["degenerate_min_edge"],
            "min_angle_deg": params["degenerate_min_angle"],
            **_repair_options(params),
            # checked as the scene will store it: the later stages need not check it again
            "stored_as": stored_frame(obj, scene),
        },
        "limits": core_workers.limits_from_parameters(params),
    }


def cut_rims(repaired):
    """``{"cut:<n>": rim positions}`` of the cut caps a repair made (a RepairResult or None)."""
    return {c.name: c.rim for c in repaired.cuts} if repaired is not None else {}


def cut_hulls(cut_rims, grow):
    """``{"cut:<n>": [grown hull of the cap's rim]}``: a cut cap is planar, so the grown hull of its
    rim holds the cap's vertices and, after tet meshing, the nodes on it (eq. 8, as attachments)."""
    return {name: [core_hulls.region_hull(rim, np.arange(len(rim)), grow=grow)] for name, rim in cut_rims.items()}


def _with_cuts(obj, scene, hulls_by_key, cuts):
    """``(hulls by key, writer)`` with the cut regions a repair just found: they replace the
    object's earlier cut regions (the surface is open where it is open now); no new cuts: the
    earlier ones stay (a surface repaired by the tendon stage comes to stage 4 closed)."""
    if not cuts:
        return hulls_by_key, None
    kept = {k: v for k, v in hulls_by_key.items() if not k.startswith(CUT_PREFIX)} | cuts
    add = _hull_writer(obj, scene, cuts, replace=False)

    def write():
        import bpy

        for key, h in hull_objects(obj, scene):
            if key.startswith(CUT_PREFIX):
                bpy.data.objects.remove(h)
        add()

    return kept, write


def self_intersections_outcome(obj, scene, job, output):
    new_v, new_f, result = output
    record = result.as_dict()
    cuts = cut_hulls(cut_rims(result.repair), job["params"]["hull_grow"])
    # what the repair did (split sheets, closed holes, dropped pieces) is reported to the user
    warnings = list(record.get("repair", {}).get("report", []))
    vertices, faces = job["vertices"], job["faces"]
    if (
        len(new_f) == len(faces)
        and len(new_v) == len(vertices)
        and np.array_equal(new_f, faces)
        and np.array_equal(new_v, vertices)
    ):
        if result.clean_as_stored:  # the scene holds these bits
            _note_clean(_fingerprint(vertices, faces))
        return Outcome(obj, record, None, warnings)
    hulls_by_key, new_hulls = _existing_or_new_hulls(obj, scene, vertices, faces, job["params"])
    hulls_by_key, cut_writer = _with_cuts(obj, scene, hulls_by_key, cuts)

    def write_hulls():
        if new_hulls:
            new_hulls()
        if cut_writer:
            cut_writer()

    writer = _topology_writer(obj, scene, new_v, new_f, hulls_by_key, write_hulls, checked=result.clean_as_stored)
    return Outcome(obj, record, writer, warnings)


def _lent(processes, call):
    """``call(job, process)`` as a function of ``job`` that borrows an idle worker process for it:
    for a thread pool of ``len(processes)`` threads, so each process runs one job at a time."""
    import queue

    idle = queue.SimpleQueue()
    for process in processes:
        idle.put(process)

    def run(job):
        process = idle.get()
        try:
            return call(job, process)
        finally:
            idle.put(process)

    return run


def each_in_workers(processes, stage, limits=None):
    """A ``run_each(function, jobs)`` for core functions of one plain-data ``job``: the jobs in the
    worker processes, results in the jobs' order; then each process drops what the stage cached
    (core.overlaps keeps the later objects' solids for the run). ``limits``: the time and memory
    limits of each job (:func:`core.workers.limits_from_parameters`)."""
    import threading

    def run_each(function, jobs):
        interrupted = threading.Event()

        def call(job, process):
            try:
                return core_workers.call_in_subprocess(
                    function,
                    name=job["name"],
                    stage=stage,
                    worker=process,
                    job=job,
                    cancel=interrupted,
                    doing=f"subtracting {len(job.get('later', ()))} later objects",
                    **(limits or {}),
                )
            except SinewError as err:
                if interrupted.is_set():
                    raise
                return core_overlaps.failed_job(job, err.message)  # this object fails, the others go on

        groups = core_overlaps.job_groups(jobs, len(processes))
        try:  # Ctrl-C or a failure: no job starts after it, the running ones are stopped
            results = core_workers.run_queued(processes, groups, lambda k, process: call(jobs[k], process), interrupted)
        finally:
            for process in processes if not interrupted.is_set() else ():
                try:
                    core_workers.call_in_subprocess(core_overlaps.release_cache, stage=stage, worker=process)
                except SinewError:
                    process.close(kill=True)
        return [results[k] for k in range(len(jobs))]

    return run_each


def overlaps(run, objects, scene, params, *, workers=1, processes=None):
    """Multi-object stage: later objects' offsets are subtracted from earlier ones (paper 3.6). The
    objects' subtractions are independent (each needs only the later ones' originals), so with
    more than one worker they run in worker processes, several at a time."""
    surfaces, roles, inputs = {}, {}, {}
    for obj in objects:
        try:
            v, f, _ = read_mesh(obj, scene)
        except SinewError as err:
            run.failures[obj.name] = str(err.with_context(obj=obj.name, stage="overlaps"))
            continue
        surfaces[obj.name], roles[obj.name], inputs[obj.name] = (v, f), obj.sinew.role, obj
    if not surfaces:
        return
    own = processes is None  # always in worker processes: a native crash or a runaway boolean ends one object
    if own:
        processes = [core_workers.Worker() for _ in range(max(1, workers))]
    try:
        new_surfaces, result = core_overlaps.remove_overlaps(
            surfaces,
            roles,
            offset=params["overlap_offset"],
            run_each=each_in_workers(processes, "overlaps", core_workers.limits_from_parameters(params)),
            stored_as={name: stored_frame(obj, scene) for name, obj in inputs.items()},
            inputs_clean=frozenset(name for name, (v, f) in surfaces.items() if known_clean(v, f)),
        )
    except SinewError as err:
        message = str(err.with_context(stage="overlaps"))
        for name in surfaces:
            run.failures[name] = message
        return
    finally:
        if own:
            for process in processes:
                process.close()
    run.extra = {
        "pairs": [p.as_dict() for p in result.pairs],
        "order": list(result.order),
        "pairs_considered": result.pairs_considered,
        "pairs_skipped_bbox": result.pairs_skipped_bbox,
    }
    pair_failures = {}
    for pair in result.failures:
        pair_failures.setdefault(pair.a, []).append(f"could not subtract {pair.b}: {pair.error}")
    for name, obj in inputs.items():
        state = result.objects[name]
        record = state.as_dict()
        record["pairs"] = [p.as_dict() for p in result.pairs if p.a == name]
        warnings = list(pair_failures.get(name, []))
        if state.status == "removed":
            run.failures[name] = (
                f"object {name!r}, stage overlaps: removed completely (it lies inside the objects subtracted from it)"
            )
            continue
        if state.status == "failed":
            run.failures[name] = f"object {name!r}, stage overlaps: {state.error}"
            continue
        if state.status == "pieces":
            warnings.append(f"cut into {state.pieces} pieces")
        if state.status == "unchanged":
            run.outcomes.append(Outcome(obj, record, None, warnings))
            continue
        v, f = surfaces[name]
        new_v, new_f = new_surfaces[name]
        hulls_by_key, new_hulls = _existing_or_new_hulls(obj, scene, v, f, params)
        run.outcomes.append(
            Outcome(
                obj,
                record,
                _topology_writer(
                    obj, scene, new_v, new_f, hulls_by_key, new_hulls, stored_clean=True, checked=state.clean_as_stored
                ),
                warnings,
            )
        )


def tet_object_of(obj, scene):
    for t in scene.objects:
        if t.sinew.kind == "tet_mesh" and t.sinew.muscle == obj.name:
            return t
    return None


def tet_arrays(tet_obj, scene):
    """``(nodes mm, tets)`` of a tet-mesh object (tets stored in ``obj['sinew_tets']``)."""
    nodes, _, _ = read_mesh(tet_obj, scene, evaluated=False)  # the tets index the mesh's own vertices
    tets = np.frombuffer(memoryview(tet_obj.data["sinew_tets"]), dtype=np.int32).reshape(-1, 4)
    return nodes, tets.astype(np.int64)


def tetmesh_job(obj, scene, params):
    """Everything meshing one object needs, read from the scene (main thread only)."""
    if obj.sinew.role == "none":
        raise SinewError("has no role; set bone, muscle, tendon, ligament or cartilage first")
    vertices, faces, _ = read_mesh(obj, scene)
    return {
        "name": obj.name,
        "vertices": vertices,
        "faces": faces,
        "sizing": core_tetmesh.sizing_from_parameters(obj.sinew.role, params),
        "backend": mesher_for(params["tet_backend"]),
        "hulls": hull_arrays(obj, scene),
        "sizing_prefix": "bone" if obj.sinew.role == "bone" else "muscle",
        "max_tets": params["tet_max_count"],
        "limits": core_workers.limits_from_parameters(params),
        # the overlap stage checked the surface it stored (these bits): the worker need not again
        "free_of_self_intersections": _fingerprint(vertices, faces) in _FOUND_CLEAN,
    }


def run_tetmesh_job(stage, job, cancel=None, worker=None):
    """Mesh in a worker process (a native crash cannot take Blender down); no bpy access, so it can
    run in a thread. ``cancel``: a threading.Event that kills the worker when set."""
    nodes, tets, result = core_tetmesh.tetrahedralize_in_subprocess(
        job["vertices"],
        job["faces"],
        sizing=job["sizing"],
        backend=job["backend"],
        name=job["name"],
        cancel=cancel,
        worker=worker,
        max_tets=job["max_tets"],
        sizing_prefix=job["sizing_prefix"],
        free_of_self_intersections=job["free_of_self_intersections"],
        **job["limits"],
    )
    sets = core_hulls.node_sets(nodes, job["hulls"], min_nodes=core_hulls.MIN_ATTACHMENT_NODES) if job["hulls"] else {}
    return nodes, tets, result, sets


def tetmesh_outcome(obj, scene, job, output):
    nodes, tets, result, sets = output
    record = result.as_dict()
    record["node_sets"] = {k: int(len(v)) for k, v in sets.items()}
    warnings = []
    if obj.sinew.role != "bone" and not any(
        n for k, n in record["node_sets"].items() if k.startswith(ATTACHMENT_PREFIX)
    ):
        warnings.append(
            "no tet node lies in an attachment hull: the FE export leaves it out of the solve "
            "unless a tie to a bone holds it"
        )

    def write():
        import bpy

        old = tet_object_of(obj, scene)
        if old is not None:
            bpy.data.objects.remove(old)
        coll = collection("Tet Meshes", scene)
        t = new_mesh_object(f"{obj.name} tets", scene, nodes, core_tetmesh.tet_boundary_faces(tets), coll)
        t.data["sinew_tets"] = tets.astype(np.int32).ravel()
        t.sinew.kind = "tet_mesh"
        t.sinew.role = obj.sinew.role
        t.sinew.muscle = obj.name
        t["sinew_backend"] = result.backend
        for key, idx in sets.items():
            set_vertex_group(t, key, idx)
        appearance.assign(t, obj.sinew.role)
        t.show_wire = True

    return Outcome(obj, record, write, warnings, changes_surface=False)


class WorkerTask:
    """One stage on several objects in worker processes, ``workers`` at a time, in the background.

    The scene is read when the task is made and written only by :meth:`finish`, both on the main
    thread; in between, threads wait on the worker processes, so Blender's interface stays live and
    a native crash in a worker cannot take Blender down. :meth:`cancel` kills the running workers;
    a cancelled task changes nothing.

    Each worker process takes the next object: starting an interpreter with numpy and scipy costs
    about as much as smoothing a small muscle. ``processes``: :class:`core.workers.Worker` objects
    to use instead of ``workers`` new ones, left running for the caller's next stage (the batch).
    """

    def __init__(self, stage, objects, scene, params, *, workers=1, processes=None):
        import threading

        self.record = stage_of(stage)
        self.stage = self.record.name
        self.scene = scene
        self.objects = list(objects)
        self.failures, self.jobs, self.results = {}, {}, {}
        self.fractions = {}  # object name -> fraction done, while it runs (stages that report it)
        # what each object was when read: the user may delete or edit it while the workers run
        self.read_as = {obj.name: (obj, _mesh_size(obj)) for obj in self.objects}
        for obj in self.objects:
            try:
                self.jobs[obj.name] = self.record.job(obj, scene, params)
            except SinewError as err:
                self.failures[obj.name] = str(err.with_context(obj=obj.name, stage=self.stage))
        self._own_processes = processes is None
        self.processes = (
            [core_workers.Worker() for _ in range(max(1, workers))] if processes is None else list(processes)
        )
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._work, daemon=True)
        self.started = time.perf_counter()

    def _work(self):
        from concurrent.futures import ThreadPoolExecutor, as_completed

        def run(job, process):
            name = job["name"]
            self.fractions[name] = 0.0  # kept after the end: :attr:`running` leaves out the finished
            return self.record.run_job(job, self._cancel, process, lambda x: self.fractions.__setitem__(name, x))

        run = _lent(self.processes, run)
        try:
            with ThreadPoolExecutor(max_workers=len(self.processes)) as pool:
                order = sorted(self.jobs, key=lambda name: -core_workers.job_size(self.jobs[name]))
                futures = {pool.submit(run, self.jobs[name]): name for name in order}
                for future in as_completed(futures):
                    name = futures[future]
                    try:
                        self.results[name] = future.result()
                    except SinewError as err:
                        self.results[name] = str(err.with_context(obj=name, stage=self.stage))
                    except Exception as err:  # a bug, not bad input: still this object's failure, never silent
                        self.results[name] = f"object {name!r}, stage {self.stage}: internal error {err!r}"
        finally:
            if self._own_processes:
                for process in self.processes:
                    process.close(kill=self._cancel.is_set())

    def start(self):
        self._thread.start()
        return self

    @property
    def done(self):
        return not self._thread.is_alive()

    @property
    def finished_count(self):
        return len(self.results)

    @property
    def running(self):
        """``{object name: fraction done}`` of the objects in the workers now, biggest first (0.0
        for a stage that does not report within an object)."""
        now = {name: x for name, x in dict(self.fractions).items() if name not in self.results}
        return {name: now[name] for name in sorted(now, key=lambda n: -core_workers.job_size(self.jobs[n]))}

    @property
    def work_done(self):
        """The fraction of the task's work done: the objects finished and the parts of those
        running, weighted by their size (:func:`core.workers.job_size`)."""
        sizes = {name: core_workers.job_size(job) for name, job in self.jobs.items()}
        total = sum(sizes.values())
        if not total:
            return 1.0
        running = self.running
        done = sum(sizes[n] for n in self.results) + sum(sizes[n] * x for n, x in running.items())
        return min(done / total, 1.0)

    def wait(self, timeout=None):
        self._thread.join(timeout)
        return self.done

    def cancel(self):
        self._cancel.set()
        self._thread.join()

    @property
    def cancelled(self):
        return self._cancel.is_set()

    def finish(self):
        """The StageRun: outcomes to apply, or failures (all of them if cancelled)."""
        run = StageRun(self.stage, failures=dict(self.failures))
        if self.cancelled:
            for name in self.jobs:
                run.failures[name] = f"object {name!r}, stage {self.stage}: cancelled"
            return run
        for name, (obj, size) in self.read_as.items():
            if name not in self.jobs:
                continue  # failed while reading the scene: already in failures
            changed = _changed_since(obj, name, size)
            if changed:
                run.failures[name] = f"object {name!r}, stage {self.stage}: {changed}"
                continue
            value = self.results.get(name, f"object {name!r}, stage {self.stage}: no result")
            if isinstance(value, str):
                run.failures[name] = value
            else:
                try:
                    run.outcomes.append(self.record.outcome(obj, self.scene, self.jobs[name], value))
                except SinewError as err:
                    run.failures[name] = str(err.with_context(obj=name, stage=self.stage))
        run.seconds = time.perf_counter() - self.started
        return run


def _mesh_size(obj):
    return (len(obj.data.vertices), len(obj.data.polygons)) if obj.type == "MESH" else None


def _changed_since(obj, name, size):
    """Why a background result no longer fits ``obj`` (None: it still does)."""
    try:
        now_name, now_size = obj.name, _mesh_size(obj)
    except ReferenceError:
        return "the object was deleted while the stage ran"
    if now_name != name:
        return f"the object was renamed to {now_name!r} while the stage ran; run it again"
    if now_size != size:
        return "the mesh was edited while the stage ran; run it again"
    return None


#: seconds between two looks at the workers' progress
PROGRESS_POLL_S = 0.5


def run_in_workers(stage, objects, scene, params, *, workers=1, processes=None, progress=None):
    """``progress(done, n, running, work)``: see :func:`compute`; called every
    :data:`PROGRESS_POLL_S` while the task runs (the caller decides what is news)."""
    task = WorkerTask(stage, objects, scene, params, workers=workers, processes=processes).start()
    try:
        while not task.wait(PROGRESS_POLL_S):
            if progress:
                progress(task.finished_count, len(task.jobs), task.running, task.work_done)
    except BaseException:  # Ctrl-C: stop the workers, and no job may start a new one
        task.cancel()
        raise
    return task.finish()


# --- one line per object for the panel's report ------------------------------------------------


def smooth_summary(r):
    return (
        f"moved {r['moved_vertices']} vertices, max {r['max_displacement_mm']:.2f} mm, "
        f"volume {r['volume_change_percent']:+.2f} %"
    )


def hulls_summary(r):
    return ", ".join(f"{k}: {n} hull(s)" for k, n in r["hulls"].items()) or "no attachment or tendon groups"


def tendon_summary(r):
    if r["status"] == "target_above":
        return f"{r['target']} lies above the muscle: no tendon"
    if r["status"] != "generated":
        return f"already reaches {r['target']} (gap {r['gap_to_bone_mm']:.1f} mm)"
    return (
        f"tendon {r['length_mm']:.1f} mm to {r['target']}, {r['rows']} rows every "
        f"{r['row_spacing_mm']:.2f} mm, gap {r['gap_to_bone_mm']:.1f} mm"
    )


def self_intersections_summary(r):
    return (
        f"{r['pairs_before']} intersecting pairs -> {r['pairs_after']}, {r['faces_removed']} faces removed, "
        f"{r['faces_split']} split"
    )


def overlaps_summary(r):
    removed = sum(p["removed_mm3"] or 0 for p in r["pairs"])
    return f"{r['status']}, {removed:.1f} mm³ removed in {len(r['pairs'])} subtraction(s)"


def tetmesh_summary(r):
    return (
        f"{r['elements']} tets ({r['backend']}), {r['inverted']} inverted, {r['loose_removed']} loose "
        f"removed, min dihedral {r['min_dihedral_deg']:.1f}°, {r['seconds']:.1f} s"
    )


# --- the stages, in pipeline order (paper Fig. 1) ----------------------------------------------

#: hulls come right after smoothing, before the first topology change, from the smoothed vertex
#: list (paper 3.8); overlaps grow with the neighbours an object meets
STAGES = (
    Stage(
        "smooth",
        "Smooth Surfaces",
        "Smoothing",
        "MOD_SMOOTH",
        "smooth_surfaces",
        "Taubin-smooth the selected surfaces, keeping their vertex order (paper 3.3)",
        core_smooth.taubin_smooth,
        job=smooth_job,
        outcome=smooth_outcome,
        doing="smoothing",
        reports_progress=True,
        estimate=lambda faces, p, workers: core_smooth.expected_seconds(
            faces,
            *(p[k] for k in ("smooth_lambda", "smooth_mu", "smooth_iterations", "smooth_keep_volume")),
            workers,
            SMOOTH_STAGE_PRODUCTS,
        ),
        summary=smooth_summary,
    ),
    Stage(
        "hulls",
        "Build Attachment Hulls",
        "Attachment Hulls",
        "MESH_ICOSPHERE",
        "build_hulls",
        "Turn the attachment and tendon vertex groups of the selected surfaces into grown convex hulls (paper 3.8)",
        core_hulls.region_hull,
        per_object=hulls,
        seconds_per_face=1e-7,
        summary=hulls_summary,
    ),
    Stage(
        "tendon",
        "Generate Missing Tendons",
        "Missing Tendons",
        "CON_TRACKTO",
        "generate_tendons",
        "Extrude each selected muscle's bottom to its foot bone, tagged as tendon with an attachment (paper 3.4)",
        core_tendons.repair_and_generate_tendon,
        job=tendon_job,
        run=run_tendon_job,
        outcome=tendon_outcome,
        doing="generating the tendon",
        seconds_per_face=2.5e-6,
        applies=lambda obj, scene: tendon_target(obj, scene),
        not_applicable="No selected muscle has a bone to grow a tendon to: set its Missing Tendon To, or the "
        "Foot Bone in this panel",
        summary=tendon_summary,
    ),
    Stage(
        "self_intersections",
        "Remove Self-Intersections",
        "Self-Intersections",
        "MOD_MESHDEFORM",
        "remove_self_intersections",
        "Repair the selected surfaces, remove their inverted folds and degenerate triangles (paper 3.5)",
        core_self_intersections.remove_self_intersections,
        job=self_intersections_job,
        outcome=self_intersections_outcome,
        doing="removing self-intersections",
        seconds_per_face=5e-6,
        summary=self_intersections_summary,
    ),
    Stage(
        "overlaps",
        "Remove Overlaps",
        "Overlaps",
        "MOD_BOOLEAN",
        "remove_overlaps",
        "Subtract a grown copy of each later selected object from each earlier one, bones last (paper 3.6)",
        core_overlaps.remove_overlaps,
        group=overlaps,
        seconds_per_face=1.5e-5,
        needs_role=True,
        summary=overlaps_summary,
    ),
    Stage(
        "tetmesh",
        "Tetrahedralize",
        "Tet Mesh",
        "MESH_DATA",
        "tetrahedralize",
        "Tet-mesh each selected surface with its role's sizing into 'Tet Meshes' (paper 3.7, Table 1)",
        core_tetmesh.tetrahedralize,
        job=tetmesh_job,
        run=run_tetmesh_job,
        outcome=tetmesh_outcome,
        needs_role=True,
        summary=tetmesh_summary,
    ),
)
STAGE_BY_NAME = {s.name: s for s in STAGES}
#: the stage names in pipeline order
ORDER = tuple(STAGE_BY_NAME)
