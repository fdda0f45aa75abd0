"""A ``core.dataset.Dataset`` (manifest or phantom) becomes Blender objects.

Each object gets its role on ``obj.sinew.role``, its attachments as vertex groups
``attachment:<bone>``, its tendon vertices as group ``tendon``, and ``missing_tendon`` as
``obj.sinew.tendon_towards``. Vertex order is the file's, so the indices stay valid.
"""
import numpy as np

from ..core.dataset import parse_axis
from . import appearance
from .meshdata import ATTACHMENT_PREFIX, TENDON_GROUP, collection, new_mesh_object, set_vertex_group

_AXIS_NAMES = {(0, 1): "+x", (0, -1): "-x", (1, 1): "+y", (1, -1): "-y", (2, 1): "+z", (2, -1): "-z"}


def axis_name(vector):
    i = int(np.argmax(np.abs(vector)))
    return _AXIS_NAMES[(i, int(np.sign(vector[i])))]


def superior_of(scene):
    return parse_axis(scene.sinew.superior)


def import_dataset(dataset, scene, *, collection_name=None):
    """Create one mesh object per dataset object; returns the objects in manifest order."""
    coll = collection(collection_name or dataset.name, scene)
    scene.sinew.superior = axis_name(dataset.superior)
    # show lengths in millimetres (display only; the unit scale is left as the user set it)
    scene.unit_settings.length_unit = "MILLIMETERS"
    objects = []
    for item in dataset.objects:
        obj = new_mesh_object(item.name, scene, item.vertices, item.faces, coll)
        obj.name = item.name  # keep the manifest's name even if Blender had to rename the mesh
        obj.sinew.role = item.role
        obj.sinew.kind = "surface"
        obj.sinew.tendon_towards = item.missing_tendon or ""
        for att in item.attachments:
            set_vertex_group(obj, ATTACHMENT_PREFIX + att.bone, att.vertices)
        appearance.assign(obj, item.role)
        if item.tendons:
            tendon = np.unique(np.concatenate(item.tendons))
            set_vertex_group(obj, TENDON_GROUP, tendon)
            inside = np.zeros(len(item.vertices), dtype=bool)
            inside[tendon] = True
            appearance.set_region_materials(obj, {"tendon": appearance.faces_within(item.faces, inside)})
        objects.append(obj)
    return objects
