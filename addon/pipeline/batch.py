"""The batch pipeline inside Blender: dataset in, the outputs of FORMAT.md out.

Runs the same stage functions as the operators (``stages.py``) on every object of a dataset.
An object that fails a stage is marked failed with a one-line error naming the stage and is
left out of later stages; the others go on. What succeeded is always written, and the exit
code is non-zero when anything failed. Bad input as a whole (manifest, stages, parameters, output
folder) is refused before anything is written; the outputs are written beside ``--out`` and
moved into it at the end (``core.output_folder``), under the names ``core.dataset.output_names``
gives the objects and the dataset.
"""

import json
import os
import threading
import time
from contextlib import redirect_stdout
from pathlib import Path

import bpy

from ...core import parameters as core_parameters
from ...core import workers as core_workers
from ...core.dataset import load_manifest, output_names
from ...core.errors import EXIT_OBJECTS_FAILED, EXIT_OK, SinewError, one_line
from ...core.export_files import WRITERS, write_files
from ...core.fe_model import configure, model_fibres, model_interfaces
from ...core.labelmap import load_labelmap_dataset, table_path_beside, write_manifest
from ...core.mesh import summary
from ...core.output_folder import REPORT, OutputFolder
from ...core.phantom import make_phantom
from ...core.atomic import atomic_write
from ...core.surface_io import write_ply
from ...core.volume_io import volume_kind
from ..adapters import fe_export, preview
from ..adapters.meshdata import ATTACHMENT_PREFIX, read_mesh
from ..adapters.scene_import import import_dataset
from . import stages
from .native_log import LOG_NAME, native_output_to

#: the stages in pipeline order (paper Fig. 1, ``stages.STAGES``), then the export of the FE model
PIPELINE = stages.ORDER + ("export",)


def is_labelmap(source):
    """A label map source: a NIfTI or NRRD file, or a folder (of one-structure NIfTI files)."""
    return (
        source is not None
        and str(source) != "phantom"
        and (volume_kind(source) is not None or Path(str(source)).is_dir())
    )


def load_source(source, params=None):
    """Put the objects of ``source`` into the scene: ``(scene, dataset name, objects, problems,
    warnings, names, dataset)``.

    ``source``: a ``sinew-dataset/1`` manifest (.json), a label map (``.nii``, ``.nii.gz``,
    ``.seg.nrrd``, ``.nrrd`` or a folder of NIfTI files, see core.labelmap), ``'phantom'``, a .blend
    whose surface objects carry roles, or None for the file Blender has open (``blender -b
    file.blend --command sinew run``). ``problems``: object name -> one-line reason it is not in
    the run. ``names``: each name of the source -> its file and solver name
    (``core.dataset.output_names``), which the objects in the scene carry. ``dataset``: the
    core Dataset (None for a .blend)."""
    if source is None or Path(str(source)).suffix.lower() == ".blend":
        if source is not None:
            if not Path(source).is_file():
                raise SinewError(f"blend file not found: {source}", stage="import")
            bpy.ops.wm.open_mainfile(filepath=str(source))
        scene = bpy.context.scene
        objects = [
            o for o in scene.objects if o.type == "MESH" and o.sinew.kind == "surface" and o.sinew.role != "none"
        ]
        if not objects:
            raise SinewError(
                f"{bpy.data.filepath or 'the open file'} has no surface objects with a Sinew role", stage="import"
            )
        name = Path(bpy.data.filepath).stem if bpy.data.filepath else scene.name
        names = output_names([o.name for o in objects])
        rename_objects(scene, names)
        return scene, name, objects, {}, [], names, None
    if str(source) == "phantom":
        dataset = make_phantom()
    elif Path(str(source)).suffix.lower() == ".json":
        dataset = load_manifest(Path(source), params)
    elif is_labelmap(source):
        dataset = load_labelmap_dataset(Path(source), params=params).dataset
    else:
        raise SinewError(
            f"cannot run on {one_line(repr(str(source)), 200)}: give a .json manifest, a label "
            "map (.nii, .nii.gz, .seg.nrrd, a folder of .nii.gz), a .blend or 'phantom'",
            stage="import",
        )
    names = output_names(dataset.names)
    scene = fresh_scene()
    objects = import_dataset(dataset.renamed(names), scene)
    return scene, dataset.name, objects, dict(dataset.problems), list(dataset.warnings), names, dataset


def rename_objects(scene, names):
    """Give a .blend's surface objects their file and solver names, and the vertex groups and
    objects that point at them the same."""
    changed = {old: new for old, new in names.items() if old != new}
    if not changed:
        return
    renamed = [scene.objects[old] for old in changed]
    for i, obj in enumerate(renamed):  # through placeholders first: a new name may be an old one
        obj.name = f"sinew-renaming-{i}"
    for obj, new in zip(renamed, changed.values()):
        obj.name = new
    for obj in scene.objects:
        if obj.sinew.muscle in changed:
            obj.sinew.muscle = changed[obj.sinew.muscle]
        if obj.sinew.tendon_towards in changed:
            obj.sinew.tendon_towards = changed[obj.sinew.tendon_towards]
        for group in obj.vertex_groups:
            bone = group.name[len(ATTACHMENT_PREFIX) :]
            if group.name.startswith(ATTACHMENT_PREFIX) and bone in changed:
                group.name = ATTACHMENT_PREFIX + changed[bone]


def input_files(source):
    """The files a run reads (manifest and its surfaces, or the .blend): never to be written."""
    if source is None or str(source) == "phantom":
        return [Path(bpy.data.filepath)] if source is None and bpy.data.filepath else []
    path = Path(source)
    if is_labelmap(path):
        table = table_path_beside(path) if path.is_file() else None
        return [path] + ([table] if table else [])
    if path.suffix.lower() != ".json" or not path.is_file():
        return [path]
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        surfaces = [
            path.parent / o["surface"]
            for o in doc.get("objects", [])
            if isinstance(o, dict) and isinstance(o.get("surface"), str)
        ]
    except (ValueError, AttributeError, TypeError, OSError, RecursionError):
        surfaces = []  # load_manifest reports what is wrong with it
    return [path, *surfaces]


def fresh_scene():
    """An empty scene to import into (add-ons and preferences stay as they are)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def check_stages(stage_names):
    """The chosen stages in pipeline order; a typo is refused before anything runs."""
    chosen = list(stage_names or PIPELINE)
    unknown = [s for s in chosen if s not in PIPELINE]
    if unknown or not chosen:
        raise SinewError(
            f"unknown stage(s) {', '.join(one_line(repr(s), 40) for s in unknown) or 'none given'}; "
            f"stages are {', '.join(PIPELINE)}",
            stage="parameters",
        )
    return [s for s in PIPELINE if s in chosen]


def worker_count(requested, n_objects, log):
    """Worker processes to start (``requested``, None: one per core): never more than objects or
    cores; a request above that is capped with one line."""
    cores = os.cpu_count() or 1
    count = max(1, min(requested or cores, cores, n_objects))
    if requested is not None and count < requested:
        log(
            f"[sinew] workers: {count}, not {requested}: at most one per object and per core "
            f"({n_objects} objects, {cores} cores)"
        )
    return count


def print_now(text):
    """A progress line, on the terminal at once (a pipe, e.g. ``| tee``, would hold it until the end)."""
    print(text, flush=True)


def run_batch(source, out_dir, *, stage_names=None, params=None, force=False, workers=None, log=print_now):
    """Run the pipeline; returns ``(report, exit_code)``.

    Bad input (manifest, stages, parameters, output folder) raises SinewError before anything is
    written; the outputs appear in ``out_dir`` all at once at the end (see core.output_folder)."""
    started = time.perf_counter()
    log = one_line_log(log)
    stages_run = check_stages(stage_names)
    values = core_parameters.validated(params)
    folder = OutputFolder(out_dir, force=force, inputs=input_files(source))
    folder.check()
    scene, name, objects, problems, load_warnings, names, dataset = load_source(source, values)
    file_name = output_names([name])[name]
    report = {
        "dataset": name,
        "source": str(source),
        "parameters": values,
        "stages_run": stages_run,
        "objects": {},
        "overlaps": [],
        "warnings": [],
        "timings_s": {},
        "names": {"dataset": {name: file_name}, "objects": names},
    }
    staging = folder.start()
    try:
        for note in folder.notes:
            log(f"[sinew] note: {note}")
        if dataset is not None and dataset.labelmap is not None:
            manifest = write_manifest(dataset.labelmap, staging / "labelmap")
            report["labelmap"] = {
                "manifest": manifest.relative_to(staging).as_posix(),
                "files": [str(p) for p in dataset.labelmap.labelmap.source_files],
                "structures": dataset.labelmap.notes,
            }
            log(
                f"[sinew] label map: {len(dataset.objects)} surfaces extracted; the manifest used is "
                f"{manifest.relative_to(staging).as_posix()} (edit and re-run it)"
            )
        changed = {k: v for k, v in names.items() if k != v}
        if changed or file_name != name:
            log(
                "[sinew] names: "
                + ", ".join(f"{k!r} -> {v}" for k, v in ({name: file_name} | changed).items() if k != v)
            )
        for obj in objects:
            report["objects"][obj.name] = {"role": obj.sinew.role, "status": "ok", "error": None, "stages": {}}
        for problem in problems.values():
            log(f"[sinew] FAILED {problem}")
        for warning in load_warnings:
            report["warnings"].append(f"import: {warning}")
            log(f"[sinew] warning import: {warning}")
        log(f"[sinew] {name}: {len(objects)} objects, {len(problems)} failed to load")
        code = run_into(
            staging, report, scene, objects, values, file_name, worker_count(workers, len(objects), log), log
        )
        report["timings_s"]["total"] = round(time.perf_counter() - started, 3)
        # keyed by the source's names; what each was written as is its "file_name"
        inverse = {v: k for k, v in names.items()}
        report["objects"] = {inverse.get(k, k): dict(v, file_name=k) for k, v in report["objects"].items()}
        report["objects"].update(
            {k: {"role": None, "status": "failed", "error": problem, "stages": {}} for k, problem in problems.items()}
        )
        report["outputs"] = sorted(p.relative_to(staging).as_posix() for p in staging.rglob("*") if p.is_file()) + [
            REPORT
        ]
        write_report(report, staging)
        folder.publish()
    finally:
        folder.discard()
    failed = [n for n, o in report["objects"].items() if o["status"] != "ok"]
    log(
        f"[sinew] wrote {folder.out} ({len(failed)} failed object(s){': ' + ', '.join(failed) if failed else ''}"
        f"{'; export failed' if report.get('export_failed') else ''})"
    )
    return report, max(code, EXIT_OBJECTS_FAILED if problems else EXIT_OK)


def one_line_log(log):
    """``log`` that never prints a control character (a name with a newline stays on its line)."""
    return lambda text: log(one_line(text, 2000))


def run_into(out, report, scene, objects, values, file_name, workers, log):
    """The stages and the outputs, written into ``out``; returns the exit code."""
    # the same worker processes for every stage: each interpreter starts once per run
    processes = [core_workers.Worker() for _ in range(workers)]
    try:
        live = run_stages(report, objects, scene, values, processes, log)
    finally:
        for process in processes:
            process.close()

    t0 = time.perf_counter()
    timings = report["timings_s"]

    def timed(key, write, *args):
        start = time.perf_counter()
        written = write(*args)
        timings[f"output_{key}"] = round(time.perf_counter() - start, 3)
        return written

    fe = None
    if "export" in report["stages_run"]:  # first: its set-up runs in workers while the surfaces are written
        fe = timed("fe_model", FEOutputs, report, live, scene, out, file_name, log, values)
    (out / "surfaces").mkdir()
    timed("surfaces", write_surfaces, report, live, scene, out)

    waited = 0.0  # in the preview, for the FE set-up and showing it: the FE model's time, not the preview's

    def fe_model_ready(wait):  # see preview.render: the FE files start as soon as the set-up is back
        nonlocal waited
        if not wait and not fe.set_up():
            return
        start = time.perf_counter()
        fe.show(report)
        showing = time.perf_counter() - start
        waited += showing
        timings["output_fe_model"] += showing

    try:
        with native_output_to(out / LOG_NAME) as blender_log:  # the render's and the saver's lines: not the user's
            timed("preview", write_preview, report, scene, out, log, fe_model_ready if fe is not None else None)
            timings["output_preview"] = round(timings["output_preview"] - waited, 3)
            if fe is not None:
                fe.show(report)  # when the preview could not render (it then never asked)
            # the saver's "Info: Saved copy as ..." is an operator report, printed through sys.stdout
            with open(blender_log, "a") as fh, redirect_stdout(fh):
                timed("blend", save_blend, out / f"{file_name}.blend")
    except BaseException:  # Ctrl-C or a failure here: the FE worker must not go on writing
        if fe is not None:
            fe.cancel()
        raise
    if fe is not None:
        start = time.perf_counter()
        fe.finish(report)
        timings["output_fe_model"] = round(timings["output_fe_model"] + time.perf_counter() - start, 3)
    timings["output"] = round(time.perf_counter() - t0, 3)
    failed = [n for n, o in report["objects"].items() if o["status"] != "ok"]
    return EXIT_OBJECTS_FAILED if failed or report.get("export_failed") else EXIT_OK


def write_preview(report, scene, out, log, fibres_ready=None):
    """``preview.png``; ``fibres_ready``: see ``preview.render``."""
    try:
        preview.render(scene, out / "preview.png", name=report["dataset"], fibres_ready=fibres_ready)
    except SinewError as err:
        report["warnings"].append(f"preview: {err}")
        log(f"[sinew] warning preview: {err}")


#: an object's own progress is shown once it has run this long (seconds): most objects take less
#: and get only the line of their end
OBJECT_PROGRESS_AFTER_S = 2.0


def progress_log(stage, log):
    """A ``progress(i, n, running=None, work=None)`` (see ``stages.compute``) that logs a line
    when there is news: objects finished (at most one such line per ``stages.PROGRESS_POLL_S``:
    a stage run here rather than in workers reports every object, and the hulls' 63 on the whole
    leg took 0.8 s), or one running for over :data:`OBJECT_PROGRESS_AFTER_S` reached the next
    tenth of its own work. The line has the time since the stage began and an estimate of the
    time left: from ``work`` (by object size, with the running objects' parts) once a tenth is
    done or an object has finished, else from the count from the second object on."""
    started, last, seen = time.perf_counter(), [0, {}, 0], {}

    def progress(i, n, running=None, work=None):
        now = time.perf_counter()
        elapsed = now - started
        tenths = {}
        for name, fraction in (running or {}).items():
            seen.setdefault(name, now)
            if fraction > 0 and now - seen[name] >= OBJECT_PROGRESS_AFTER_S and fraction < 1:
                tenths[name] = int(10 * fraction)
        risen = any(t > last[1].get(name, 0) for name, t in tenths.items())
        # the workers' polls come at least PROGRESS_POLL_S apart, so each lands in a later interval
        interval = int(elapsed / stages.PROGRESS_POLL_S)
        if not risen and (i == last[0] or interval <= last[2]):
            return
        last[0], last[1], last[2] = i, {**last[1], **tenths}, interval
        objects = "".join(f", {name} {10 * t} %" for name, t in tenths.items())
        if work is not None and 0 < work < 1 and (i >= 1 or work >= 0.1):
            left = f", about {elapsed / work * (1 - work):.0f} s left"
        elif work is None and 1 < i < n:
            left = f", about {elapsed / i * (n - i):.0f} s left"
        else:
            left = ""
        log(f"[sinew] {stage}: {i}/{n} objects done{objects}, {elapsed:.1f} s{left}")

    return progress


def run_stages(report, objects, scene, values, processes, log):
    """The chosen stages in order; an object that fails one is left out of the later ones.
    Returns the objects that passed them all."""
    live = list(objects)
    for record in [s for s in stages.STAGES if s.name in report["stages_run"]]:
        stage = record.name
        todo = [o for o in live if record.applies_to(o, scene)]
        expected = record.expected_seconds(todo, values, len(processes))
        faces = sum(len(o.data.polygons) for o in todo)
        log(
            f"[sinew] {stage}: {len(todo)} object(s), {faces} triangles"
            + (f", expected about {expected:.0f} s" if expected is not None and expected >= 1 else "")
        )
        run = stages.compute(record, todo, scene, values, processes=processes, progress=progress_log(stage, log))
        for outcome in run.outcomes:
            outcome.apply(scene, stage)
            report["objects"][outcome.obj.name]["stages"][stage] = outcome.record
        for failed_name, message in run.failures.items():
            report["objects"][failed_name].update(status="failed", error=message)
            log(f"[sinew] FAILED {message}")
        for warning in run.warnings():
            report["warnings"].append(f"{stage}: {warning}")
            log(f"[sinew] warning {stage}: {warning}")
        if stage == "overlaps":
            report["overlaps"] = [
                {k: p[k] for k in ("a", "b", "volume_before_mm3", "volume_after_mm3", "removed_mm3", "method", "error")}
                for p in run.extra.get("pairs", [])
            ]
        live = [o for o in live if o.name not in run.failures]
        report["timings_s"][stage] = round(run.seconds, 3)
        log(f"[sinew] {stage}: {len(run.outcomes)} done, {len(run.failures)} failed, {run.seconds:.1f} s")
    return live


def write_surfaces(report, objects, scene, out):
    """Each cleaned surface; its report numbers are measured on what is written."""
    for obj in objects:
        vertices, faces, _ = read_mesh(obj, scene)
        write_ply(out / "surfaces" / f"{obj.name}.ply", vertices, faces)
        record = summary(vertices, faces)
        record["self_intersections"] = stages.self_intersection_count(vertices, faces)
        report["objects"][obj.name]["surface"] = record


class InWorker:
    """``function(**kwargs)`` (core, plain data) in a worker process, from a thread started at
    once, so that Blender goes on meanwhile; :meth:`result` waits for it."""

    def __init__(self, function, doing, **kwargs):
        self._cancel = threading.Event()
        self._outcome = (None, None)
        self._thread = threading.Thread(target=self._run, args=(function, doing, kwargs), daemon=True)
        self._thread.start()

    def _run(self, function, doing, kwargs):
        try:
            value = core_workers.call_in_subprocess(
                function, stage="export", doing=doing, cancel=self._cancel, **kwargs
            )
            self._outcome = (value, None)
        except SinewError as err:  # its own error, or the worker failed (crashed, ran out of memory)
            self._outcome = (None, err)

    def cancel(self):
        self._cancel.set()
        self._thread.join()

    def done(self):
        """Whether :meth:`result` would return at once."""
        return not self._thread.is_alive()

    def result(self):
        """The function's value; its SinewError raised here."""
        try:
            self._thread.join()
        except BaseException:  # Ctrl-C while waiting
            self.cancel()
            raise
        value, err = self._outcome
        if err is not None:
            raise err
        return value


class FEOutputs:
    """The FE model's outputs, in worker processes while Blender renders the preview: the model
    is read from the tet meshes here, its fibres and interfaces computed in two workers
    (``core.fe_model.model_fibres``, ``model_interfaces``); :meth:`show` sets it up with them
    (``core.fe_model.configure``), shows its fibres in the scene (the preview's fibre
    view draws them) and has the worker write the .feb, .inp and .vtu; :meth:`finish` waits for
    them and puts their results in the report."""

    def __init__(self, report, objects, scene, out, name, log, values):
        self.log, self.values, self.scene = log, values, scene
        self.out = out
        self.paths = {fmt: str(out / f"{name}.{fmt}") for fmt in WRITERS}
        self.setup = self.files = None
        names = {o.name for o in objects if stages.tet_object_of(o, scene) is not None}
        try:
            model, self.dropped = fe_export.model_of(scene, name, names)
        except SinewError as err:
            self._warn(report, f"export: {err}")
            return
        self.model = model
        # configure's two costly halves side by side, each in a worker of its own
        self.setup = (
            InWorker(model_fibres, "computing the muscles' fibres", model=model, params=values),
            InWorker(model_interfaces, "finding the interfaces", model=model, params=values),
        )

    def set_up(self):
        """Whether :meth:`show` would not wait: the set-up's workers are done (or there are none)."""
        return self.setup is None or all(job.done() for job in self.setup)

    def _warn(self, report, text):
        report["warnings"].append(text)
        self.log(f"[sinew] warning {text}")

    def show(self, report):
        """The set-up model's record and fibres into the report and the scene; starts the files.
        Once: later calls do nothing."""
        setup, self.setup = self.setup, None
        if setup is None:
            return
        model = self.model
        try:
            fibres, interfaces = (job.result() for job in setup)
            configure(model, self.values, fibres=fibres, interfaces=interfaces)
        except SinewError as err:
            for job in setup:
                job.cancel()
            self._warn(report, f"export: {err}")
            return
        report["fe_model"] = model.setup
        for warning in model.setup_warnings:
            self._warn(report, f"export: {warning}")
        # the files first: the worker writes them while Blender draws the fibre lines (which only read the model)
        self.files = InWorker(
            write_files, "writing the FE files", model=model, paths=self.paths, inp_flavour=self.values["inp_flavour"]
        )
        fe_export.show_fibres(self.scene, model, self.values["fibre_lines"])
        for part, bone in self.dropped:
            self._warn(report, f"export: {part}: attachment to {bone} dropped (no tet mesh of {bone})")

    def cancel(self):
        for job in (*(self.setup or ()), self.files):
            if job is not None:
                job.cancel()

    def finish(self, report):
        if self.files is None:
            return
        try:
            written = self.files.result()
        except SinewError as err:  # the worker itself failed: every file
            written = {fmt: str(err) for fmt in self.paths}
        report["files"] = {}
        for fmt, result in written.items():
            if isinstance(result, str):
                report["warnings"].append(f"export {fmt}: {result}")
                report.setdefault("export_failed", []).append(fmt)
                self.log(f"[sinew] FAILED export {fmt}: {result}")
                continue
            # relative to the output folder: ``out`` is the staging folder, renamed when the run ends
            report["files"][fmt] = result.as_dict() | {"path": Path(result.path).relative_to(self.out).as_posix()}
            for part, why in result.left_out.items():
                report["warnings"].append(f"export {fmt}: {part} left out: {why}")
                if fmt == "inp":  # the same parts for each solver format: said once
                    self.log(f"[sinew] warning export: {part} left out of the solve: {why}")
            if fmt == "vtu":  # every part is in the .vtu: take the per-object numbers from it
                for part, entry in result.parts.items():
                    obj = report["objects"][part]
                    obj["tets"] = {
                        k: entry[k]
                        for k in ("nodes", "elements", "inverted", "min_dihedral_deg", "max_radius_edge")
                        if k in entry
                    }
                    obj["tets"]["loose_removed"] = obj["stages"].get("tetmesh", {}).get("loose_removed", 0)
                    obj["node_sets"] = entry.get("node_sets", {})


def save_blend(path):
    tmp = path.with_name(path.name + ".tmp.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False)
    tmp.replace(path)


def write_report(report, out):
    with atomic_write(out / "report.json", "w") as fh:
        json.dump(report, fh, indent=1, default=float)
