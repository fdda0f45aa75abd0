"""Scene parameters and per-object Sinew settings, stored in the .blend.

The scene's parameter properties are generated from ``core.parameters.PARAMETERS`` so the panel,
the batch run and the report share one table of names, defaults and tooltips.
"""

import bpy

from ..core import parameters as core_parameters

ROLE_ITEMS = (
    ("none", "None", "Not part of the FE model"),
    ("bone", "Bone", "Rigid body; processed last in overlap removal"),
    ("muscle", "Muscle", "Deformable soft tissue"),
    ("tendon", "Tendon", "Stiffer deformable soft tissue"),
    ("ligament", "Ligament", "Deformable soft tissue"),
    ("cartilage", "Cartilage", "Deformable soft tissue"),
)
KIND_ITEMS = (
    ("surface", "Surface", "A segmented surface of the model"),
    ("attachment_hull", "Attachment hull", "Region where a muscle attaches to a bone"),
    ("tendon_hull", "Tendon hull", "Region of a muscle that is tendon"),
    (
        "cut_hull",
        "Cut hull",
        "Cap where the scan's field of view cut the structure: a region (node set) for boundary conditions",
    ),
    ("tet_mesh", "Tet mesh", "Tetrahedral mesh made from a surface"),
    ("tet_cut", "Tet cut view", "The tets of a tet mesh on one side of a plane, for looking inside"),
    ("original", "Original", "Input kept unchanged for comparison"),
    ("fibres", "Fibres", "Lines along a muscle's fibre directions, made by the FE model export"),
)


def _parameter_property(p):
    """A property for one row of the parameter table. The values are millimetres whatever the
    scene's unit scale, so a length is labelled "(mm)" rather than given Blender's DISTANCE subtype
    (which would show 2.0 as 2 m, or 2000 mm, in a metre scene); a percentage gets the PERCENTAGE
    subtype, which only adds the sign."""
    name = p.label if p.unit in (None, "%") else f"{p.label} ({p.unit})"
    common = {"name": name, "description": p.description, "default": p.default}
    if isinstance(p.default, bool):
        return bpy.props.BoolProperty(**common)
    if p.choices:
        return bpy.props.EnumProperty(items=[(c, c, "") for c in p.choices], **common)
    if isinstance(p.default, int):
        return bpy.props.IntProperty(min=int(p.minimum), max=int(p.maximum), **common)
    return bpy.props.FloatProperty(
        min=p.minimum, max=p.maximum, precision=3, subtype="PERCENTAGE" if p.unit == "%" else "NONE", **common
    )


SinewParameters = type(
    "SinewParameters",
    (bpy.types.PropertyGroup,),
    {
        "__annotations__": {p.name: _parameter_property(p) for p in core_parameters.PARAMETERS},
        "__doc__": "Pipeline parameters (paper Appendix B, Table 1)",
    },
)


def parameters_of(scene):
    """The scene's parameters as a plain dict for ``core``."""
    props = scene.sinew.parameters
    return core_parameters.validated({p.name: getattr(props, p.name) for p in core_parameters.PARAMETERS})


def set_parameters(scene, values):
    props = scene.sinew.parameters
    for name, value in core_parameters.validated(values).items():
        setattr(props, name, value)


class SinewSceneSettings(bpy.types.PropertyGroup):
    parameters: bpy.props.PointerProperty(type=SinewParameters)
    keep_originals: bpy.props.BoolProperty(
        name="Keep Originals",
        default=True,
        description="Before a stage changes an object, keep a hidden copy in the 'Originals' collection",
    )
    superior: bpy.props.EnumProperty(
        name="Superior",
        default="+z",
        description="Direction from the feet to the head in this scene",
        items=[(a, a, "") for a in ("+x", "-x", "+y", "-y", "+z", "-z")],
    )
    tendon_target: bpy.props.StringProperty(
        name="Foot Bone",
        description="Bone the generated tendons reach; empty: each muscle's own target "
        "(set at import from the manifest's missing_tendon)",
    )
    last_report: bpy.props.StringProperty(
        name="Last Report", description="JSON record of the last stage run, shown in the panel"
    )
    stage_states: bpy.props.StringProperty(
        name="Stage States",
        description="JSON: each stage run in this scene, done or failed, with its "
        "one-line report (shown in the stage's panel)",
    )


class SinewObjectSettings(bpy.types.PropertyGroup):
    role: bpy.props.EnumProperty(
        name="Role", items=ROLE_ITEMS, default="none", description="Anatomical role of this object in the FE model"
    )
    kind: bpy.props.EnumProperty(
        name="Kind", items=KIND_ITEMS, default="surface", description="What Sinew made this object for"
    )
    muscle: bpy.props.StringProperty(name="Muscle", description="For hulls and tet meshes: the muscle/object")
    bone: bpy.props.StringProperty(name="Bone", description="For attachment hulls: the bone attached to")
    tendon_towards: bpy.props.StringProperty(
        name="Missing Tendon To", description="Bone to which a missing tendon is generated (empty: none)"
    )


CLASSES = (SinewParameters, SinewSceneSettings, SinewObjectSettings)


def register_properties():
    bpy.types.Scene.sinew = bpy.props.PointerProperty(type=SinewSceneSettings)
    bpy.types.Object.sinew = bpy.props.PointerProperty(type=SinewObjectSettings)


def unregister_properties():
    del bpy.types.Object.sinew
    del bpy.types.Scene.sinew
