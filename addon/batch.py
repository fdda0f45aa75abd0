"""The batch pipeline inside Blender: dataset in, the outputs of FORMAT.md out.

Runs the same stage functions as the operators (``stages.py``) on every object of a dataset.
An object that fails a stage is marked failed with a one-line error naming the stage and is
left out of later stages; the others go on. What succeeded is always written, and the exit
code is non-zero when anything failed.
"""
import json
import time
from pathlib import Path

import bpy

from ..core import parameters as core_parameters
from ..core.dataset import load_manifest
from ..core.errors import SinewError
from ..core.mesh import summary
from ..core.phantom import make_phantom
from ..core.surface_io import atomic_write, write_ply
from . import stages
from .meshdata import read_mesh
from .scene_import import import_dataset

#: stages in pipeline order (paper Fig. 1)
PIPELINE = ("smooth",)


def load_source(source):
    """``'phantom'`` or a path to a ``sinew-dataset/1`` manifest -> Dataset."""
    if str(source) == "phantom":
        return make_phantom()
    path = Path(source)
    if path.suffix.lower() == ".json":
        return load_manifest(path)
    raise SinewError(f"cannot run on {source!r}: give a .json manifest or 'phantom'", stage="import")


def prepare_output(out_dir, force):
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not force:
        raise SinewError(f"output folder {out} exists and is not empty (use --force to overwrite)",
                         stage="output")
    (out / "surfaces").mkdir(parents=True, exist_ok=True)
    return out


def fresh_scene():
    """An empty scene to import into (add-ons and preferences stay as they are)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def run_batch(source, out_dir, *, stage_names=None, params=None, force=False, log=print):
    """Run the pipeline; returns ``(report, exit_code)``."""
    started = time.perf_counter()
    out = prepare_output(out_dir, force)
    dataset = load_source(source)
    values = core_parameters.validated(params)
    chosen = list(stage_names or PIPELINE)
    unknown = [s for s in chosen if s not in PIPELINE]
    if unknown:
        raise SinewError(f"unknown stage(s) {', '.join(unknown)}; stages are {', '.join(PIPELINE)}",
                         stage="parameters")

    scene = fresh_scene()
    objects = import_dataset(dataset, scene)
    report = {"dataset": dataset.name, "source": str(source), "parameters": values,
              "stages_run": [s for s in PIPELINE if s in chosen],
              "objects": {}, "overlaps": [], "warnings": [], "timings_s": {}}
    for obj in objects:
        report["objects"][obj.name] = {"role": obj.sinew.role, "status": "ok", "error": None, "stages": {}}
    for name, problem in dataset.problems.items():
        report["objects"][name] = {"role": None, "status": "failed", "error": problem, "stages": {}}
        log(f"[sinew] FAILED {problem}")
    log(f"[sinew] {dataset.name}: {len(objects)} objects imported, {len(dataset.problems)} failed")

    live = list(objects)
    for stage in report["stages_run"]:
        t0 = time.perf_counter()
        run = stages.compute(stage, live, scene, values,
                             progress=lambda i, n, s=stage: log(f"[sinew] {s}: {i}/{n}"))
        for outcome in run.outcomes:
            outcome.apply(scene, stage)
            report["objects"][outcome.obj.name]["stages"][stage] = outcome.record
        for name, message in run.failures.items():
            entry = report["objects"][name]
            entry.update(status="failed", error=message)
            log(f"[sinew] FAILED {message}")
        for warning in run.warnings():
            report["warnings"].append(f"{stage}: {warning}")
            log(f"[sinew] warning {stage}: {warning}")
        live = [o for o in live if o.name not in run.failures]
        report["timings_s"][stage] = round(time.perf_counter() - t0, 3)
        log(f"[sinew] {stage}: done in {report['timings_s'][stage]:.1f} s")

    write_outputs(report, live, scene, out, dataset.name)
    report["timings_s"]["total"] = round(time.perf_counter() - started, 3)
    write_report(report, out)
    failed = [n for n, o in report["objects"].items() if o["status"] != "ok"]
    log(f"[sinew] wrote {out} ({len(failed)} failed object(s){': ' + ', '.join(failed) if failed else ''})")
    return report, (1 if failed else 0)


def write_outputs(report, objects, scene, out, name):
    """Surfaces and the .blend; the report's numbers are measured on what is written."""
    for obj in objects:
        vertices, faces, _ = read_mesh(obj, scene)
        write_ply(out / "surfaces" / f"{obj.name}.ply", vertices, faces)
        report["objects"][obj.name]["surface"] = summary(vertices, faces)
    blend = out / f"{name}.blend"
    tmp = blend.with_name(blend.name + ".tmp.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False)
    tmp.replace(blend)


def write_report(report, out):
    with atomic_write(out / "report.json", "w") as fh:
        json.dump(report, fh, indent=1, default=float)
