"""A ``core.dataset.Dataset`` (manifest or phantom) becomes Blender objects.

Each object gets its role on ``obj.sinew.role``, its attachments as vertex groups
``attachment:<bone>``, its tendon vertices as group ``tendon``, and ``missing_tendon`` as
``obj.sinew.tendon_towards``. Vertex order is the file's, so the indices stay valid.
"""

import hashlib

import numpy as np

from ...core.dataset import parse_axis
from . import appearance
from .meshdata import ATTACHMENT_PREFIX, TENDON_GROUP, collection, new_mesh_object, set_vertex_group

#: Blender keeps at most 63 bytes of a name (object, vertex group); an object's name must also fit
#: into its bone's attachment group ``attachment:<name>``
MAX_NAME_BYTES = 63 - len(ATTACHMENT_PREFIX.encode())
#: the custom property holding an object's name in the source when Blender's had to differ
SOURCE_NAME = "sinew_source_name"

_AXIS_NAMES = {(0, 1): "+x", (0, -1): "-x", (1, 1): "+y", (1, -1): "-y", (2, 1): "+z", (2, -1): "-z"}


def axis_name(vector):
    i = int(np.argmax(np.abs(vector)))
    return _AXIS_NAMES[(i, int(np.sign(vector[i])))]


def superior_of(scene):
    return parse_axis(scene.sinew.superior)


def blender_names(names):
    """``{name: name in Blender}``: a name of more than MAX_NAME_BYTES (UTF-8) keeps its start, cut
    at a character, plus ``_`` and 8 hex digits of a hash of the whole, so that it stays unique and
    traceable; shorter names are kept as they are."""
    out = {}
    for name in names:
        data = name.encode("utf-8", "surrogatepass")
        if len(data) <= MAX_NAME_BYTES:
            out[name] = name
            continue
        digest = hashlib.sha1(data).hexdigest()[:8]
        head = data[: MAX_NAME_BYTES - 9].decode("utf-8", "ignore")  # "ignore": a cut multi-byte character
        out[name] = f"{head}_{digest}"
    return out


def import_dataset(dataset, scene, *, collection_name=None):
    """Create one mesh object per dataset object; returns the objects in manifest order.

    An object whose name Blender cannot hold as it is (too long, or taken by another object)
    keeps its source name in the custom property ``sinew_source_name`` (see :func:`renamed`)."""
    mapping = blender_names(dataset.names)
    source_of = {new: old for old, new in mapping.items()}
    if any(old != new for old, new in mapping.items()):
        dataset = dataset.renamed(mapping)
    coll_name = collection_name or dataset.name
    coll = collection(blender_names([coll_name])[coll_name], scene)
    scene.sinew.superior = axis_name(dataset.superior)
    # show lengths in millimetres (display only; the unit scale is left as the user set it)
    scene.unit_settings.length_unit = "MILLIMETERS"
    objects = []
    for item in dataset.objects:
        obj = new_mesh_object(item.name, scene, item.vertices, item.faces, coll)
        obj.name = item.name  # keep the manifest's name even if Blender had to rename the mesh
        if obj.name != source_of.get(item.name, item.name):
            obj[SOURCE_NAME] = source_of.get(item.name, item.name)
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


def renamed(objects):
    """One line naming the objects whose Blender name is not their source name, or None."""
    changed = [o for o in objects if SOURCE_NAME in o]
    if not changed:
        return None
    first = changed[0]
    return (
        f"{len(changed)} object name(s) changed for Blender (at most {MAX_NAME_BYTES} bytes, unique), e.g. "
        f"{first[SOURCE_NAME][:40]!r}... -> {first.name!r}; each keeps its source name in the custom property "
        f"{SOURCE_NAME}"
    )
