"""Constants and the result records of self-intersection removal."""

from dataclasses import asdict, dataclass, field

import numpy as np

from ..repair import RepairResult
from ..parameters import defaults


STAGE = "self_intersections"
DEFAULT = defaults()
_MAX_ROUNDS = 12  # perturbation rounds before giving up on a degenerate configuration
_PERTURB = 1e-5  # perturbation, as a fraction of the median edge length
_GENERIC = 1e-3  # "too close to call" band, as a fraction of the perturbation

# ----------------------------------------------------------------------------------------------
# result records


@dataclass
class DegenerateResult:
    edges_collapsed: int = 0
    short_edges_left: int = 0  # shorter than min_edge but collapsing would break the surface
    edges_flipped: int = 0
    needles_left: int = 0
    duplicate_faces_removed: int = 0
    opposite_faces_removed: int = 0
    sliver_faces_removed: int = 0  # faces of components enclosing no volume (slivers, specks)
    faces_before: int = 0
    faces_after: int = 0

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass
class SelfIntersectionResult:
    pairs_before: int = 0
    pairs_after: int = 0
    faces_removed: int = 0  # input faces with no part in the output
    faces_split: int = 0  # input faces cut along an intersection curve
    faces_reoriented: int = 0  # faces flipped to make the input consistently oriented
    holes_closed: int = 0
    patches: int = 0  # pieces between intersection curves
    patches_kept: int = 0
    shells: int = 0  # closed components of the output
    cavities_filled: int = 0  # inner shells (winding-0 pockets) left out
    cavity_volume: float = 0.0  # mm^3 they enclosed
    seed_face: int = -1  # seed triangle (index into the input faces)
    perturbed_vertices: int = 0  # vertices moved ~1e-5 edge lengths to reach general position
    volume_before: float = 0.0
    volume_after: float = 0.0
    # with ``stored_as``: crossing pairs that appeared once stored (float32), removed; whether the
    # surface returned, as stored, was checked free of crossings
    crossings_once_stored: int = 0
    clean_as_stored: bool = False
    degenerate: DegenerateResult = field(default_factory=DegenerateResult)
    repair: RepairResult = field(default_factory=RepairResult)  # split, holes, pieces

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["degenerate"] = self.degenerate.as_dict()
        d["repair"] = self.repair.as_dict()
        return d


class _NotGeneric(Exception):
    """Internal: the faces given are in a degenerate configuration; perturb them and retry."""

    def __init__(self, faces):
        super().__init__("degenerate configuration")
        self.faces = np.unique(np.asarray(faces, dtype=np.int64))
