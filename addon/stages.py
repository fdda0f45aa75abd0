"""Each pipeline stage on Blender objects: read arrays, call ``core``, write back.

Operators and the batch run both call these, so both take the same path. Every stage works
in two phases: ``compute`` runs ``core`` on all objects without touching the scene and
collects one :class:`Outcome` (or a one-line failure) per object; ``Outcome.apply`` then
writes into the scene. An operator applies nothing unless every object succeeded, so a
failing stage leaves the scene as it was; the batch run applies what succeeded.
"""
from dataclasses import dataclass, field

from ..core.errors import SinewError
from ..core.smooth import taubin_smooth
from .meshdata import keep_original, read_mesh, write_coordinates


@dataclass
class Outcome:
    obj: object
    record: dict
    write: object  # callable() -> None that changes the scene
    warnings: list = field(default_factory=list)

    def apply(self, scene, stage):
        if scene.sinew.keep_originals:
            keep_original(self.obj, scene, stage)
        self.write()


@dataclass
class StageRun:
    stage: str
    outcomes: list = field(default_factory=list)
    failures: dict = field(default_factory=dict)  # object name -> one-line message

    def records(self):
        return {o.obj.name: o.record for o in self.outcomes}

    def warnings(self):
        return [f"{o.obj.name}: {w}" for o in self.outcomes for w in o.warnings]


def compute(stage, objects, scene, params, *, progress=None):
    """Run ``STAGES[stage]`` on each object; never raises for one object's bad input."""
    run = StageRun(stage)
    for i, obj in enumerate(objects):
        try:
            run.outcomes.append(STAGES[stage](obj, scene, params))
        except SinewError as err:
            run.failures[obj.name] = str(err.with_context(obj=obj.name, stage=stage))
        if progress:
            progress(i + 1, len(objects))
    return run


def smooth(obj, scene, params):
    vertices, faces, triangulated = read_mesh(obj, scene)
    new_vertices, result = taubin_smooth(
        vertices, faces, lam=params["smooth_lambda"], mu=params["smooth_mu"],
        iterations=params["smooth_iterations"], volume_warning_percent=params["smooth_volume_warning"])
    record = result.as_dict()
    record["triangulated_polygons"] = triangulated
    warnings = [result.warning] if result.warning else []
    return Outcome(obj, record, lambda: write_coordinates(obj, scene, new_vertices), warnings)


STAGES = {"smooth": smooth}
