"""Label map input (issue 14): readers, affines, surfaces, roles, attachments, bad input.

The label map is made from the real lower-leg surfaces (tests/labelmap_data.py): voxelised at
1 x 1 x 4 mm on a rotated, mirrored, offset grid, written as .nii.gz and .seg.nrrd; the
extracted surfaces must land on the originals.
"""

import gzip
import json
import struct

import numpy as np
import pytest
import trimesh
from conftest import SCENES
from scipy.spatial import cKDTree

from core.dataset import load_manifest
from core.errors import SinewError
from core.labelmap import (
    guess_role,
    label_surface,
    labelmap_dataset,
    load_labelmap,
    write_manifest,
)
from core.mesh import signed_volume, topology
from core.volume_io import read_volume, write_nifti, write_nrrd
from tests.labelmap_data import distances, scene_labelmap

MANIFEST = SCENES / "vhf_lower_leg_l.json"
pytestmark = pytest.mark.skipif(not MANIFEST.exists(), reason="needs ../shared/data")


@pytest.fixture(scope="module")
def scene():
    return scene_labelmap(MANIFEST)


@pytest.fixture(scope="module")
def nifti_source(scene, tmp_path_factory):
    folder = tmp_path_factory.mktemp("nifti")
    write_nifti(folder / "leg.nii.gz", scene.data, scene.affine)
    (folder / "leg.json").write_text(json.dumps({str(i + 1): {"name": n} for i, n in enumerate(scene.names)}))
    return folder / "leg.nii.gz"


@pytest.fixture(scope="module")
def extracted(nifti_source):
    return labelmap_dataset(load_labelmap(nifti_source))


def test_affine_read_back_exactly(scene, nifti_source, tmp_path):
    volume = read_volume(nifti_source)
    assert np.abs(volume.affine - scene.affine).max() < 1e-4  # float32 header fields
    assert np.linalg.det(volume.affine[:3, :3]) < 0  # the mirror survived
    assert np.array_equal(volume.data, scene.data)
    write_nrrd(tmp_path / "leg.nrrd", scene.data, scene.affine)  # written in LPS, read back in RAS
    back = read_volume(tmp_path / "leg.nrrd")
    assert np.allclose(back.affine, scene.affine, atol=1e-9)
    assert np.array_equal(back.data, scene.data)


def test_qform_only_and_pixdim_only(scene, nifti_source, tmp_path):
    """sform_code 0: the quaternion qform gives the same affine; both 0: pixdim scaling."""
    raw = bytearray(gzip.decompress(nifti_source.read_bytes()))
    struct.pack_into("<h", raw, 254, 0)
    (tmp_path / "q.nii").write_bytes(raw)
    assert np.abs(read_volume(tmp_path / "q.nii").affine - scene.affine).max() < 1e-3
    struct.pack_into("<h", raw, 252, 0)
    (tmp_path / "p.nii").write_bytes(raw)
    assert np.allclose(read_volume(tmp_path / "p.nii").affine, np.diag([1.0, 1.0, 4.0, 1.0]))


def test_surfaces_land_on_the_originals(scene, extracted):
    ds = extracted.dataset
    assert not ds.problems
    assert sorted(ds.names) == sorted(scene.names)
    assert np.array_equal(ds.superior, [0.0, 0.0, 1.0])
    rows = {}
    for obj in ds.objects:
        mean, p95 = distances(obj.vertices, obj.faces, scene.surfaces[obj.name])
        rows[obj.name] = (mean, p95)
        assert mean < 0.45 and p95 < 1.2, (obj.name, mean, p95)
        top = topology(obj.faces)
        assert top.closed and top.oriented, obj.name
        assert signed_volume(obj.vertices, obj.faces) > 0, obj.name  # outward
    print("mean / p95 distance to the originals (mm):", {k: (round(m, 2), round(p, 2)) for k, (m, p) in rows.items()})
    assert np.mean([m for m, _ in rows.values()]) < 0.32


def test_roles_from_names(scene, extracted):
    assert {o.name: o.role for o in extracted.dataset.objects} == dict(zip(scene.names, scene.roles))
    assert [
        guess_role(n)
        for n in (
            "femur_left",
            "hip_right",
            "Patella",
            "medial meniscus",
            "ACL ligament",
            "Achilles tendon",
            "femoral_cartilage",
            "vastus_lateralis",
            "os_coxae",
        )
    ] == ["bone", "bone", "bone", "cartilage", "ligament", "tendon", "cartilage", "muscle", "bone"]


def test_attachments_cover_the_manifests(scene, extracted):
    """Each attachment of the manifest (derived by proximity on the originals) is found from the
    volume: most of its vertices lie within 3 mm of a found attachment vertex to the same bone."""
    ds = extracted.dataset
    coverage = {}
    for entry in scene.manifest["objects"]:
        for att in entry.get("attachments", []):
            found = [a for a in ds.get(entry["name"]).attachments if a.bone == att["bone"]]
            assert found, (entry["name"], att["bone"])
            points = ds.get(entry["name"]).vertices[found[0].vertices]
            original = scene.surfaces[entry["name"]][0][att["vertices"]]
            coverage[(entry["name"], att["bone"])] = float((cKDTree(points).query(original)[0] < 3.0).mean())
    print("attachment coverage:", {f"{m}->{b}": round(c, 2) for (m, b), c in coverage.items()})
    assert min(coverage.values()) > 0.5
    assert np.mean(list(coverage.values())) > 0.8


def test_tendon_candidates_are_the_manifests(scene, extracted):
    expected = {o["name"]: o.get("missing_tendon", {}).get("towards") for o in scene.manifest["objects"]}
    assert {o.name: o.missing_tendon for o in extracted.dataset.objects} == expected


def test_seg_nrrd_layered_and_folder(scene, tmp_path):
    """A layered 3D Slicer segmentation (bones in layer 0, muscles in layer 1, overlapping
    allowed) and a folder of one-structure files give the same structures."""
    bones = [i for i, r in enumerate(scene.roles) if r == "bone"]
    layers = np.zeros((2,) + scene.data.shape, dtype=np.uint8)
    header = {}
    for s, name in enumerate(scene.names):
        layer = 0 if s in bones else 1
        layers[layer][scene.data == s + 1] = s + 1
        header |= {f"Segment{s}_Name": name, f"Segment{s}_LabelValue": str(s + 1), f"Segment{s}_Layer": str(layer)}
    write_nrrd(tmp_path / "leg.seg.nrrd", layers, scene.affine, header=header)
    lm = load_labelmap(tmp_path / "leg.seg.nrrd")
    assert [s.name for s in lm.structures] == scene.names and not lm.problems
    assert np.allclose(lm.affine, scene.affine)
    folder = tmp_path / "structures"
    folder.mkdir()
    for s, name in enumerate(scene.names[:3]):
        write_nifti(folder / f"{name}.nii.gz", (scene.data == s + 1).astype(np.uint8), scene.affine)
    by_folder = labelmap_dataset(load_labelmap(folder))
    by_seg = labelmap_dataset(load_labelmap(tmp_path / "leg.seg.nrrd"))
    for name in scene.names[:3]:
        a, b = by_folder.dataset.get(name), by_seg.dataset.get(name)
        assert np.allclose(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_border_touching_label_is_closed():
    """A structure filling the volume up to its faces (and a mirrored anisotropic affine)."""
    mask = np.zeros((12, 10, 8), dtype=bool)
    mask[:, 2:8, :] = True
    mask[3:6, 4:6, 0:4] = False  # a notch open to the border
    affine = np.diag([-0.5, 0.7, 3.0, 1.0])
    affine[:3, 3] = (100, -20, 7)
    s = label_surface(mask, affine)
    mesh = trimesh.Trimesh(s.vertices, s.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # within half a voxel around the voxel centres (they span 11 x 5 x 7 steps)
    box = np.ptp(s.vertices, axis=0)
    assert np.all(box > np.array([5.5, 3.5, 21.0])) and np.all(box <= np.array([6.0, 4.2, 24.0]) + 1e-9)


def test_manifest_written_and_rerun(extracted, tmp_path):
    path = write_manifest(extracted, tmp_path / "labelmap")
    again = load_manifest(path)
    assert again.names == extracted.dataset.names and not again.problems
    for a, b in zip(again.objects, extracted.dataset.objects):
        assert np.allclose(a.vertices, b.vertices, atol=1e-4) and np.array_equal(a.faces, b.faces)
        assert [(x.bone, x.vertices.tolist()) for x in a.attachments] == [
            (x.bone, x.vertices.tolist()) for x in b.attachments
        ]
        assert a.missing_tendon == b.missing_tendon


def test_manifest_pointing_at_a_labelmap(nifti_source, tmp_path):
    manifest = tmp_path / "m.json"
    manifest.write_text(
        json.dumps(
            {
                "format": "sinew-dataset/1",
                "name": "leg_from_volume",
                "labelmap": str(nifti_source),
                "label_table": str(nifti_source.with_suffix("").with_suffix(".json")),
            }
        )
    )
    ds = load_manifest(manifest)
    assert ds.name == "leg_from_volume" and len(ds.objects) == 11 and ds.labelmap is not None
    manifest.write_text(json.dumps({"format": "sinew-dataset/1", "labelmap": str(nifti_source), "objects": []}))
    with pytest.raises(SinewError, match="either 'labelmap' or 'objects'"):
        load_manifest(manifest)


# ------------------------------------------------------------------------------ bad input


def _small(tmp_path, data, affine=None, table=None):
    affine = np.diag([1.0, 1.0, 2.0, 1.0]) if affine is None else affine
    write_nifti(tmp_path / "v.nii.gz", data, affine)
    if table is not None:
        (tmp_path / "v.json").write_text(json.dumps(table))
    return tmp_path / "v.nii.gz"


def _blocks():
    data = np.zeros((20, 20, 10), dtype=np.int16)
    data[2:8, 2:8, 2:8] = 1
    data[10:16, 10:16, 2:8] = 2
    return data


def test_label_without_voxels_and_unknown_value(tmp_path):
    data = _blocks()
    data[2:5, 12:15, 2:5] = 7  # not in the table
    path = _small(tmp_path, data, table={"1": "tibia", "2": "soleus", "3": "fibula"})
    result = labelmap_dataset(load_labelmap(path))
    assert result.dataset.names == ["tibia", "soleus"]
    problems = result.dataset.problems
    assert "label 3 has no voxels" in problems["fibula"] and "not in the label table" in problems["label 7"]
    assert all("\n" not in p for p in problems.values())


@pytest.mark.parametrize(
    "case, message",
    [
        ("float", "non-integer values"),
        ("4d", "4-D volume"),
        ("header", "missing NIfTI-1 header"),
        ("short", "cut short"),
        ("singular", "singular"),
        ("magic", "NIfTI-1 magic"),
        ("gzip", "gzip"),
        ("nrrd_header", "NRRD header"),
        ("nrrd_space", "space directions"),
    ],
)
def test_bad_volumes_are_one_line(tmp_path, case, message):
    path = tmp_path / ("v.nrrd" if case.startswith("nrrd") else "v.nii")
    if case == "float":
        write_nifti(path, np.random.default_rng(0).random((4, 4, 4)).astype(np.float32), np.eye(4))
    elif case == "4d":
        write_nifti(path, np.ones((4, 4, 4, 2), dtype=np.uint8), np.eye(4))
    elif case == "singular":
        write_nifti(path, np.ones((4, 4, 4), dtype=np.uint8), np.diag([1.0, 1.0, 1.0, 1.0]))
        raw = bytearray(path.read_bytes())
        struct.pack_into("<12f", raw, 280, 1, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0)  # third axis zero
        path.write_bytes(raw)
    elif case == "nrrd_header":
        path.write_bytes(b"P5\n4 4\n255\n" + bytes(16))
    elif case == "nrrd_space":
        write_nrrd(path, np.ones((4, 4, 4), dtype=np.uint8), np.eye(4))
        raw = path.read_bytes().replace(b"space directions: (", b"space directions: (1,2)(", 1)
        path.write_bytes(raw)
    else:
        write_nifti(path, np.ones((4, 4, 4), dtype=np.uint8), np.eye(4))
        raw = bytearray(path.read_bytes())
        if case == "header":
            raw[:4] = b"\0\0\0\0"
        elif case == "short":
            raw = raw[:360]
        elif case == "magic":
            raw[344:348] = b"abcd"
        elif case == "gzip":
            path = tmp_path / "v.nii.gz"
            raw = gzip.compress(bytes(raw))[:-30]
        path.write_bytes(bytes(raw))
    with pytest.raises(SinewError, match=message) as err:
        load_labelmap(path)
    assert "\n" not in str(err.value)


def test_bad_file_in_a_folder_leaves_the_others(tmp_path):
    data = _blocks()
    write_nifti(tmp_path / "tibia.nii.gz", (data == 1).astype(np.uint8), np.eye(4))
    write_nifti(tmp_path / "soleus.nii.gz", (data == 2).astype(np.uint8), np.eye(4))
    write_nifti(tmp_path / "empty.nii.gz", np.zeros_like(data, dtype=np.uint8), np.eye(4))
    write_nifti(tmp_path / "moved.nii.gz", (data == 2).astype(np.uint8), np.diag([2.0, 1, 1, 1]))
    (tmp_path / "broken.nii").write_bytes(b"not a nifti")
    result = labelmap_dataset(load_labelmap(tmp_path))
    assert sorted(result.dataset.names) == ["soleus", "tibia"]
    assert set(result.dataset.problems) == {"empty", "moved", "broken"}
    assert "no voxels" in result.dataset.problems["empty"] and "grid" in result.dataset.problems["moved"]


def test_reader_and_writer_agree_with_nibabel_and_pynrrd(scene, nifti_source, tmp_path):
    """Independent check (when nibabel / pynrrd are installed, test-only: nibabel 5.3.2, pynrrd 1.1.1)."""
    nib = pytest.importorskip("nibabel")
    image = nib.load(str(nifti_source))
    assert np.allclose(image.affine, read_volume(nifti_source).affine, atol=1e-4)
    assert np.array_equal(np.asarray(image.dataobj), scene.data)
    for sform, qform in ((1, 0), (0, 1)):  # nibabel writes, we read; an oblique mirrored affine
        out = nib.Nifti1Image(scene.data, scene.affine)
        out.set_sform(scene.affine if sform else None, code=sform)
        out.set_qform(scene.affine if qform else None, code=qform)
        nib.save(out, str(tmp_path / f"nib{sform}{qform}.nii.gz"))
        back = read_volume(tmp_path / f"nib{sform}{qform}.nii.gz")
        assert np.abs(back.affine - scene.affine).max() < 1e-3 and np.array_equal(back.data, scene.data)
    nrrd = pytest.importorskip("nrrd")
    write_nrrd(tmp_path / "leg.seg.nrrd", scene.data, scene.affine, header={"Segment0_Name": "tibia_l"})
    data, header = nrrd.read(str(tmp_path / "leg.seg.nrrd"))
    assert np.array_equal(data, scene.data) and header["Segment0_Name"] == "tibia_l"
    lps = np.diag([-1.0, -1.0, 1.0]) @ scene.affine[:3]
    assert np.allclose(header["space directions"], lps[:, :3].T) and np.allclose(header["space origin"], lps[:, 3])
