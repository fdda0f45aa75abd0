"""Every tunable of the pipeline, with its default (paper Appendix B and Table 1) and what it does.

This table is the one source: the Blender panel builds its properties and tooltips from it,
the batch run reads overrides from a TOML file into it, and report.json records it.
"""

import tomllib
from dataclasses import dataclass
from pathlib import Path

from .errors import SinewError


@dataclass(frozen=True)
class Parameter:
    name: str
    default: object
    stage: str
    label: str
    description: str
    minimum: float = None
    maximum: float = None
    choices: tuple = None  # for text parameters with a fixed set of values
    unit: str = None  # what the number is in: "mm", "mm²", "mm³", "°" or "%" (shown beside the label)


PARAMETERS = (
    Parameter(
        "smooth_lambda",
        0.33,
        "smooth",
        "λ",
        "Taubin shrink factor λ (paper 3.3): each step moves a vertex this fraction towards the mean of its neighbours",
        0.0001,
        1.0,
    ),
    Parameter(
        "smooth_mu",
        -0.331,
        "smooth",
        "μ",
        "Taubin inflate factor μ (< -λ): the second step of each "
        "iteration moves vertices back out, which keeps the volume",
        -1.0,
        -0.0001,
    ),
    Parameter("smooth_iterations", 1000, "smooth", "Iterations", "Number N of λ|μ iteration pairs", 0, 100000),
    Parameter(
        "smooth_keep_volume",
        True,
        "smooth",
        "Keep Volume",
        "After the λ|μ iterations, give back along "
        "the normals the broad part of what they moved (a low-pass of each vertex's normal displacement), "
        "then close the rest of the gap with a uniform offset, so that each object keeps its volume "
        "(plain Taubin shrinks small or coarse objects: gemellus −26 %, lateral collateral ligament "
        "−48 %); off: the paper's plain Taubin",
    ),
    Parameter(
        "smooth_volume_warning",
        1.0,
        "smooth",
        "Volume warning",
        "Warn when smoothing changes an object's volume by more than this percentage",
        0.0,
        100.0,
        unit="%",
    ),
    Parameter(
        "smooth_max_volume_change",
        90.0,
        "smooth",
        "Max volume change",
        "Smoothing fails for an "
        "object whose λ|μ iterations change its volume by more than this percentage, before any is given "
        "back: the surface has collapsed or blown up (too many iterations for its size or resolution; "
        "at N=1000 the real surfaces change by at most 48 %)",
        1.0,
        1000.0,
        unit="%",
    ),
    Parameter(
        "smooth_max_volume_growth",
        10.0,
        "smooth",
        "Max volume growth",
        "Smoothing fails for an "
        "object whose λ|μ iterations grow its volume by more than this percentage, before any is given "
        "back: run very long, Taubin's filter amplifies the lowest frequencies and distorts the shape "
        "(N=100000 grows a cuneiform by 63 %); at N=1000 no real surface grows by more than 0.1 %",
        0.1,
        1000.0,
        unit="%",
    ),
    Parameter(
        "tendon_theta",
        60.0,
        "tendon",
        "Bottom angle θ",
        "Faces whose normal is within θ degrees of "
        "straight down join the muscle's bottom region, which is extruded to the foot",
        1.0,
        89.0,
        unit="°",
    ),
    Parameter(
        "tendon_row_spacing",
        2.0,
        "tendon",
        "Row spacing",
        "Distance in mm between the rows of vertices that fill the gap between muscle and foot",
        0.1,
        50.0,
        unit="mm",
    ),
    Parameter(
        "tendon_end_scale",
        0.4,
        "tendon",
        "End width",
        "The generated tendon narrows towards the foot "
        "to this fraction of the muscle's cross-section (1: the paper's straight extrusion; narrower "
        "tendons keep neighbouring generated tendons from overlapping)",
        0.05,
        1.0,
    ),
    Parameter(
        "tendon_min_end_width",
        8.0,
        "tendon",
        "Min end width",
        "The taper stops at this width (mm), "
        "so that the tendon's end still holds tet nodes for its attachment to the bone",
        0.0,
        100.0,
        unit="mm",
    ),
    Parameter(
        "tendon_smooth_iterations",
        50,
        "tendon",
        "Tendon smoothing",
        "Taubin iterations on the generated part only (the rest of the muscle stays fixed)",
        0,
        10000,
    ),
    Parameter(
        "degenerate_min_edge",
        0.5,
        "self_intersections",
        "Min edge ε_e",
        "Edges shorter than this (mm) are collapsed to their midpoint",
        0.0,
        10.0,
        unit="mm",
    ),
    Parameter(
        "degenerate_min_angle",
        0.01,
        "self_intersections",
        "Min angle ε_α",
        "Triangles with an angle below this (degrees) get their longest edge flipped",
        0.0,
        10.0,
        unit="°",
    ),
    Parameter(
        "close_holes",
        True,
        "self_intersections",
        "Close Holes",
        "Cap the holes of open surfaces "
        "(each boundary loop triangulated in its best-fit plane); nearly planar caps are cuts of the "
        "scan's field of view and kept as regions cut:<n>. Off: an open surface stops with a message",
    ),
    Parameter(
        "cut_flatness",
        0.25,
        "self_intersections",
        "Cut flatness",
        "A hole whose rim lies within "
        "this fraction of its radius from one plane, with the whole surface on one side of it, is a cut "
        "of the field of view (its cap becomes a region cut:<n> for boundary conditions)",
        0.0,
        1.0,
    ),
    Parameter(
        "cut_min_area",
        10.0,
        "self_intersections",
        "Cut min area",
        "Smaller planar holes (mm^2) are "
        "defects, not cuts of the field of view: the thinnest structures a 1 mm in-plane scan resolves "
        "(tendons of ~4 mm) still have 12 mm^2 or more",
        0.0,
        1e6,
        unit="mm²",
    ),
    Parameter(
        "min_piece_volume",
        10.0,
        "self_intersections",
        "Min piece volume",
        "Pieces of a surface "
        "enclosing less than this (mm^3) are dropped as segmentation noise (the largest piece is "
        "always kept): 2.5 voxels of a 1 x 1 x 4 mm scan, less than one tet of the muscle sizing "
        "(14 mm^3)",
        0.0,
        1e6,
        unit="mm³",
    ),
    Parameter(
        "overlap_offset",
        1.0,
        "overlaps",
        "Offset λ",
        "Each later object is grown by this distance (mm) before it is subtracted from an earlier one, leaving a gap",
        0.0,
        20.0,
        unit="mm",
    ),
    Parameter(
        "hull_grow",
        0.5,
        "hulls",
        "Hull growth",
        "Attachment and tendon hulls are grown by this distance (mm) so that nodes on their surface count as inside",
        0.0,
        20.0,
        unit="mm",
    ),
    Parameter(
        "labelmap_attachment_distance",
        1.0,
        "labelmap",
        "Attachment distance",
        "A label map's muscle "
        "surface vertex whose outside voxel lies within this distance (mm) of a bone label is attached to "
        "that bone (0: only where muscle and bone voxels touch)",
        0.0,
        50.0,
        unit="mm",
    ),
    Parameter(
        "labelmap_tendon_gap",
        12.0,
        "labelmap",
        "Tendon gap",
        "A label map's muscle whose inferior end "
        "lies farther than this (mm) from every bone gets a tendon generated towards the bone below it",
        0.0,
        1000.0,
        unit="mm",
    ),
    Parameter(
        "tet_backend",
        "auto",
        "tetmesh",
        "Mesher",
        "auto: gmsh (surface remeshed to the sizing below, "
        "then HXT) for clean closed surfaces, fTetWild (pytetwild) where defects remain; or force one (cgal: "
        "CGAL Mesh_3, only where the optional cgal package is installed)",
        choices=("auto", "gmsh", "cgal", "tetwild"),
    ),
    Parameter(
        "muscle_facet_angle",
        30.0,
        "tetmesh",
        "Facet angle",
        "Lower bound of surface facet angles "
        "(degrees) for soft tissue (CGAL; gmsh's remeshed triangles are near-equilateral anyway)",
        1.0,
        30.0,
        unit="°",
    ),
    Parameter(
        "muscle_facet_size",
        5.0,
        "tetmesh",
        "Facet size",
        "Upper bound of the surface triangles' circumradius (mm) for soft tissue",
        0.1,
        1000.0,
        unit="mm",
    ),
    Parameter(
        "muscle_facet_distance",
        0.5,
        "tetmesh",
        "Facet distance",
        "Upper bound of the distance (mm) "
        "between the surface triangles and the input surface, soft tissue (gmsh: sets the edge length "
        "from the surface's curvature)",
        0.01,
        100.0,
        unit="mm",
    ),
    Parameter(
        "muscle_cell_radius_edge",
        1.25,
        "tetmesh",
        "Radius-edge",
        "Upper bound of the tets' circumradius / shortest edge, soft tissue (CGAL)",
        1.0,
        10.0,
    ),
    Parameter(
        "muscle_cell_size",
        3.0,
        "tetmesh",
        "Cell size",
        "Upper bound of tet size (mm), soft tissue: CGAL bounds the circumradius, gmsh the edge length",
        0.1,
        1000.0,
        unit="mm",
    ),
    Parameter(
        "muscle_perturb_bound",
        0.0,
        "tetmesh",
        "Perturb to",
        "CGAL only: its sliver perturbation raises the "
        "worst dihedral angles of soft tissue meshes and stops once all are above this (degrees; 0: as "
        "far as it gets, at most 10 s per object)",
        0.0,
        30.0,
        unit="°",
    ),
    Parameter(
        "bone_facet_angle",
        30.0,
        "tetmesh",
        "Facet angle",
        "Lower bound of surface facet angles (degrees) for bones (CGAL)",
        1.0,
        30.0,
        unit="°",
    ),
    Parameter(
        "bone_facet_size",
        15.0,
        "tetmesh",
        "Facet size",
        "Upper bound of the surface triangles' circumradius (mm) for bones",
        0.1,
        1000.0,
        unit="mm",
    ),
    Parameter(
        "bone_facet_distance",
        0.75,
        "tetmesh",
        "Facet distance",
        "Upper bound of the distance (mm) "
        "between the surface triangles and the input surface, bones (gmsh: sets the edge length from "
        "the surface's curvature)",
        0.01,
        100.0,
        unit="mm",
    ),
    Parameter(
        "bone_cell_radius_edge",
        4.0,
        "tetmesh",
        "Radius-edge",
        "Upper bound of the tets' circumradius / shortest edge, bones (CGAL)",
        1.0,
        10.0,
    ),
    Parameter(
        "bone_cell_size",
        100.0,
        "tetmesh",
        "Cell size",
        "Upper bound of tet size (mm), bones (rigid, so coarse): CGAL bounds the circumradius, gmsh the edge length",
        0.1,
        10000.0,
        unit="mm",
    ),
    Parameter(
        "bone_perturb_bound",
        5.0,
        "tetmesh",
        "Perturb to",
        "CGAL only: its sliver perturbation on bone meshes "
        "stops once every dihedral angle is above this (degrees; 0: as far as it gets). Bones are rigid, "
        "their tets never deform, and perturbing further took seconds per bone",
        0.0,
        30.0,
        unit="°",
    ),
    Parameter(
        "tet_max_count",
        2_000_000,
        "tetmesh",
        "Max tets",
        "An object whose sizing would make more "
        "tets than this (estimated from its volume and the edge length before meshing) is refused with a "
        "message naming the sizing to raise, instead of growing a worker until memory runs out (the Table 1 "
        "muscle sizing gives soleus_l 50k tets)",
        1000,
        1_000_000_000,
    ),
    Parameter(
        "interface_distance",
        2.0,
        "export",
        "Interface distance",
        "Parts whose tet-mesh boundaries come "
        "within this distance (mm) and face each other get an interface there: the 1 mm overlap offset plus "
        "up to 0.5 mm the meshing moves each surface (facet distance); 0: no interfaces",
        0.0,
        50.0,
        unit="mm",
    ),
    Parameter(
        "interface_soft_soft",
        "sliding",
        "export",
        "Soft / soft",
        "Interface between two soft-tissue parts "
        "(muscle, tendon, ligament, cartilage): sliding (frictionless contact), tied, or none",
        choices=("sliding", "tied", "none"),
    ),
    Parameter(
        "interface_muscle_bone",
        "sliding",
        "export",
        "Muscle / bone",
        "Interface between a muscle and a bone beyond its attachments",
        choices=("sliding", "tied", "none"),
    ),
    Parameter(
        "interface_tendon_bone",
        "tied",
        "export",
        "Tendon / bone",
        "Interface between tendon (a tendon part, "
        "or a muscle's tendon faces) and a bone: tied beyond its attachment nodes",
        choices=("sliding", "tied", "none"),
    ),
    Parameter(
        "interface_ligament_bone",
        "tied",
        "export",
        "Ligament / bone",
        "Interface between a ligament and a bone",
        choices=("sliding", "tied", "none"),
    ),
    Parameter(
        "interface_cartilage_bone",
        "tied",
        "export",
        "Cartilage / bone",
        "Interface between a cartilage and a bone (its bone: cartilage is bound to it)",
        choices=("sliding", "tied", "none"),
    ),
    Parameter(
        "attachment_min_nodes",
        10,
        "export",
        "Min attachment nodes",
        "Warn when an attachment binds fewer "
        "tet nodes than this to its bone (3 hold a part still, but bind it at points)",
        0,
        100000,
    ),
    Parameter(
        "tendon_bind_length",
        10.0,
        "export",
        "Tendon end bound",
        "A generated tendon's attachment to its foot bone binds every tendon node up to this far "
        "(mm) above the tendon's lowest node: its whole end (about its last five 2 mm rows), not only "
        "the few tip nodes its hull, made before meshing, holds; 0: the hull's nodes only",
        0.0,
        100.0,
        unit="mm",
    ),
    Parameter(
        "muscle_material",
        "trans iso Mooney-Rivlin",
        "export",
        "Muscle material",
        "FEBio material of muscle: "
        "transversely isotropic along the fibres (trans iso Mooney-Rivlin), or isotropic neo-Hookean. "
        "CalculiX gets a transversely isotropic linear material along the same fibres, or isotropic",
        choices=("trans iso Mooney-Rivlin", "neo-Hookean"),
    ),
    Parameter(
        "muscle_fibre_modulus",
        0.2,
        "export",
        "Fibre modulus",
        "Muscle's extra stiffness along its fibres "
        "(MPa) at small strain: CalculiX's E along the fibre is the muscle's E plus this; FEBio's fibre law "
        "has this initial slope",
        0.0,
        1000.0,
    ),
    Parameter(
        "fibre_smoothing",
        3,
        "export",
        "Fibre smoothing",
        "Passes of averaging the fibre field over neighbouring tets (through their nodes) after the Laplace solve",
        0,
        100,
    ),
    Parameter(
        "inp_flavour",
        "calculix",
        "export",
        ".inp flavour",
        "The .inp for CalculiX (its equation solver named on *STATIC, SOLVER=..., a parameter Abaqus "
        "refuses) or for Abaqus (only keywords and parameters both accept; ccx solves it too, with its "
        "default solver)",
        choices=("calculix", "abaqus"),
    ),
    Parameter(
        "fibre_lines",
        200,
        "export",
        "Fibre lines",
        "Fibre lines per muscle shown in Blender (the collection Fibres; preview.png's fibre view draws up to 50 "
        "of them); 0: none",
        0,
        10000,
    ),
    Parameter(
        "bone_step_displacement",
        2.0,
        "export",
        "Bone step",
        "A second load step moves the lowest bone "
        "(the foot, or the lowest of the leg) this far down (mm) with gravity still on; 0: gravity only",
        0.0,
        100.0,
        unit="mm",
    ),
    Parameter(
        "worker_time_limit",
        1800,
        "limits",
        "Time limit (s)",
        "A worker process that runs one stage on "
        "one object for longer than this (seconds) is stopped and that object fails (0: no limit; "
        "the slowest default run, fTetWild on soleus_l, takes ~6 min)",
        0,
        604800,
    ),
    Parameter(
        "worker_memory_limit",
        8192,
        "limits",
        "Memory limit (MB)",
        "Each worker process may allocate at "
        "most this much address space (MB; Linux and macOS): beyond it the object fails, not the machine "
        "(0: no limit; below ~1000 MB numpy and the meshers cannot even load)",
        0,
        1_048_576,
    ),
)
BY_NAME = {p.name: p for p in PARAMETERS}


def defaults() -> dict[str, object]:
    return {p.name: p.default for p in PARAMETERS}


def validated(values: dict[str, object] | None) -> dict[str, object]:
    """Defaults overridden by ``values``; unknown names or out-of-range values raise SinewError."""
    out = defaults()
    for name, value in (values or {}).items():
        if name not in BY_NAME:
            raise SinewError(f"unknown parameter {name!r}", stage="parameters")
        p = BY_NAME[name]
        if isinstance(p.default, bool):
            if not isinstance(value, bool):
                raise SinewError(f"parameter {name} must be true or false; got {value!r}", stage="parameters")
        elif p.choices:
            if value not in p.choices:
                raise SinewError(
                    f"parameter {name} must be one of {', '.join(p.choices)}; got {value!r}", stage="parameters"
                )
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SinewError(f"parameter {name} must be a number; got {value!r}", stage="parameters")
            if isinstance(p.default, int) and not float(value).is_integer():
                raise SinewError(f"parameter {name} must be a whole number; got {value!r}", stage="parameters")
            if not (p.minimum <= value <= p.maximum):
                raise SinewError(f"parameter {name}={value} outside {p.minimum}..{p.maximum}", stage="parameters")
            value = type(p.default)(value)
        out[name] = value
    return out


def load_toml(path: Path | str) -> dict[str, object]:
    """Parameters from a TOML file: flat ``name = value`` or grouped in tables by stage
    (``[smooth]``, ``[tetmesh]``, ...: a name must sit under its own stage's table)."""
    label = f"parameter file {path}"
    try:
        if Path(path).exists() and not Path(path).is_dir() and not Path(path).is_file():
            raise SinewError(f"{label} is not a regular file", stage="parameters")  # a FIFO would block
        with open(path, "rb") as fh:
            data = fh.read(1 << 20)
            if fh.read(1):
                raise SinewError(f"{label} is more than 1 MiB: not a parameter file", stage="parameters")
    except FileNotFoundError:
        raise SinewError(f"parameter file not found: {path}", stage="parameters")
    except IsADirectoryError:
        raise SinewError(f"{label} is a folder, not a file", stage="parameters")
    except OSError as err:
        raise SinewError(f"{label}: cannot read it ({err.strerror})", stage="parameters")
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise SinewError(
            f"{label} is not UTF-8 (byte 0x{data[err.start]:02x} at offset {err.start}); save it as UTF-8",
            stage="parameters",
        )
    except tomllib.TOMLDecodeError as err:
        raise SinewError(f"{label} is not valid TOML: {err}", stage="parameters")
    stages = {p.stage for p in PARAMETERS}
    flat = {}
    for key, value in doc.items():
        if isinstance(value, dict):
            if key not in stages:
                raise SinewError(
                    f"{label}: unknown table [{key}] (tables are the stages: {', '.join(sorted(stages))})",
                    stage="parameters",
                )
            for name, item in value.items():
                if name in BY_NAME and BY_NAME[name].stage != key:
                    raise SinewError(
                        f"{label}: {name} belongs under [{BY_NAME[name].stage}], not [{key}]", stage="parameters"
                    )
                if name in flat:
                    raise SinewError(f"{label}: {name} is given twice", stage="parameters")
                flat[name] = item
        elif key in flat:
            raise SinewError(f"{label}: {key} is given twice", stage="parameters")
        else:
            flat[key] = value
    try:
        return validated(flat)
    except SinewError as err:
        raise SinewError(f"{label}: {err.message}", stage="parameters")


def save_toml(path: Path | str, values: dict[str, object]) -> None:
    """Write parameters grouped by stage (a preset file ``load_toml`` reads back)."""
    from .atomic import atomic_write

    lines = []
    for stage in dict.fromkeys(p.stage for p in PARAMETERS):
        lines.append(f"[{stage}]")
        for p in PARAMETERS:
            if p.stage == stage:
                v = values.get(p.name, p.default)
                text = f'"{v}"' if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else repr(v)
                lines.append(f"{p.name} = {text}")
        lines.append("")
    with atomic_write(path, "w") as fh:
        fh.write("\n".join(lines))
