import numpy as np
import manifold3d as m3

from core.mesh import signed_volume, topology
from core.phantom import KNOWN, make_phantom


def manifold(obj):
    return m3.Manifold(m3.Mesh(vert_properties=obj.vertices.astype(np.float32), tri_verts=obj.faces.astype(np.uint32)))


def test_deterministic():
    a, b = make_phantom(), make_phantom()
    for x, y in zip(a.objects, b.objects):
        assert np.array_equal(x.vertices, y.vertices) and np.array_equal(x.faces, y.faces)


def test_closed_oriented_surfaces(phantom):
    assert set(phantom.names) == set(KNOWN["bones"]) | set(KNOWN["muscles"])
    for obj in phantom.objects:
        topo = topology(obj.faces)
        assert topo.closed and topo.oriented and topo.components == 1, obj.name
        assert signed_volume(obj.vertices, obj.faces) > 0
        assert manifold(obj).status() == m3.Error.NoError


def test_known_overlap_is_the_only_one(phantom):
    solids = {o.name: manifold(o) for o in phantom.objects}
    names = phantom.names
    overlapping = {
        (a, b) for i, a in enumerate(names) for b in names[i + 1 :] if (solids[a] ^ solids[b]).volume() > 1.0
    }
    a, b = KNOWN["overlap"]
    assert overlapping == {tuple(sorted((a, b), key=names.index))}
    assert (solids[a] ^ solids[b]).volume() > 1000  # a few mm deep along the whole belly


def test_missing_tendon_gap_and_attachments(phantom):
    muscle, bone = KNOWN["missing_tendon"]
    m, b = phantom.get(muscle), phantom.get(bone)
    assert m.missing_tendon == bone
    gap = m.vertices[:, 2].min() - b.vertices[:, 2].max()
    assert 95 < gap < 110
    for obj in phantom.objects:
        for att in obj.attachments:
            assert len(att.vertices) >= 20, (obj.name, att.bone)
            assert att.bone in phantom.names
    assert phantom.get("tibialis_anterior").tendons[0].size > 0
