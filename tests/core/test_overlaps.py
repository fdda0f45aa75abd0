"""Overlap removal (paper 3.6): constructed solids, the phantom and the real knee pair.

Volumes are re-measured here with manifold3d on the returned arrays, and gaps with plain
distances, independently of the stage's own bookkeeping.
"""

import json
from pathlib import Path

import manifold3d as m3
import numpy as np
import pytest
import trimesh

from core.mesh import signed_volume, topology
from core.overlaps import processing_order, raw_offset, remove_overlaps

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
KNEE = SHARED / "data" / "scenes" / "vhf_knee_l.json"


def sphere(centre, radius, subdivisions=3):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + centre, np.asarray(s.faces, dtype=np.int64)


def box(lo, hi):
    b = trimesh.creation.box(bounds=[lo, hi])
    return np.asarray(b.vertices, dtype=float), np.asarray(b.faces, dtype=np.int64)


def solid(v, f):
    return m3.Manifold(
        m3.Mesh64(vert_properties=np.ascontiguousarray(v, np.float64), tri_verts=np.ascontiguousarray(f, np.uint32))
    )


def overlap_volume(a, b):
    return (solid(*a) ^ solid(*b)).volume()


def test_processing_order_soft_tissue_first_bones_last():
    objects = [
        ("femur", "bone", 500.0),
        ("vl", "muscle", 300.0),
        ("acl", "ligament", 5.0),
        ("patella", "bone", 50.0),
        ("vm", "muscle", 400.0),
        ("cart", "cartilage", 20.0),
    ]
    assert processing_order(objects) == ["vm", "vl", "cart", "acl", "femur", "patella"]


def test_raw_offset_moves_along_normals():
    v, f = sphere([0, 0, 0], 10.0)
    out = raw_offset(v, f, 1.5)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 11.5, atol=1e-3)  # face-averaged normals
    np.testing.assert_allclose(raw_offset(v, f, 0.0), v)


def test_spheres_and_bone():
    big = sphere([0, 0, 0], 10.0)
    small = sphere([12, 0, 0], 5.0)
    bone = box([-4, -4, -30], [4, 4, -6])  # pokes into the big sphere from below
    far = sphere([200, 0, 0], 3.0)  # touches nothing
    surfaces = {"bone": bone, "small": small, "far": far, "big": big}
    roles = {"bone": "bone", "small": "muscle", "far": "muscle", "big": "muscle"}
    new, res = remove_overlaps(surfaces, roles, offset=1.0)
    assert res.order == ["big", "small", "far", "bone"]
    # pairs whose boxes (b grown by the offset) touch: big-small, big-bone; all others skipped
    assert sorted((p.a, p.b) for p in res.pairs) == [("big", "bone"), ("big", "small")]
    assert res.pairs_considered == 6 and res.pairs_skipped_bbox == 4 and res.subtractions == 2
    for p in res.pairs:
        assert p.method == "manifold3d" and p.error is None
        assert p.volume_before_mm3 == pytest.approx(overlap_volume(surfaces["big"], surfaces[p.b]), rel=1e-9)
        assert p.volume_before_mm3 > 10.0
        assert p.volume_after_mm3 == 0.0
        assert overlap_volume(new["big"], surfaces[p.b]) < 1e-6  # re-measured on the output
    # later objects are never changed, and come back as the very same arrays
    for name in ("small", "far", "bone"):
        assert new[name][0] is surfaces[name][0] and new[name][1] is surfaces[name][1]
        assert res.objects[name].status == "unchanged"
    v, f = new["big"]
    topo = topology(f)
    assert topo.closed and topo.oriented and topo.components == 1
    assert res.objects["big"].status == "cut"
    assert res.objects["big"].volume_after_mm3 == pytest.approx(signed_volume(v, f), rel=1e-9)
    # the offset keeps a ~1 mm gap: no vertex of the result is within 0.9 mm of the small sphere
    d = np.linalg.norm(v - [12, 0, 0], axis=1) - 5.0
    assert d.min() > 0.9
    json.dumps(res.as_dict())


def test_pairs_whose_boxes_meet_but_not_their_surfaces_cost_no_subtraction_and_change_nothing():
    """A later object in a corner of the box, 3 mm clear of the sphere: the intersection with the
    original says the offset misses it, before or after a real cut of the same object."""
    big = sphere([0, 0, 0], 10.0)
    bone = box([-4, -4, -30], [4, 4, -6])
    corner = sphere([9.0, 9.0, 9.0], 2.0)  # its box touches big's; its surface is 3.6 mm off
    surfaces = {"big": big, "corner": corner, "bone": bone}
    roles = {"big": "muscle", "corner": "muscle", "bone": "bone"}
    new, res = remove_overlaps(surfaces, roles, offset=1.0)
    assert res.order == ["big", "corner", "bone"]
    pairs = {(p.a, p.b): p for p in res.pairs}
    miss = pairs[("big", "corner")]
    assert (miss.volume_before_mm3, miss.volume_after_mm3, miss.removed_mm3, miss.method) == (
        0.0,
        0.0,
        0.0,
        "manifold3d",
    )
    assert pairs[("big", "bone")].removed_mm3 > 100.0
    expected = solid(*big) - solid(raw_offset(*bone, 1.0), bone[1])
    assert solid(*new["big"]).volume() == pytest.approx(expected.volume(), rel=1e-3)
    # the miss alone: the object comes back as the very same arrays
    new, res = remove_overlaps({"big": big, "corner": corner}, {"big": "muscle", "corner": "muscle"}, offset=1.0)
    assert res.subtractions == 1 and res.objects["big"].status == "unchanged"
    assert new["big"][0] is big[0] and new["big"][1] is big[1]


def test_object_inside_a_bone_is_removed_and_reported():
    bone = box([-20, -20, -20], [20, 20, 20])
    inner = sphere([0, 0, 0], 5.0)
    new, res = remove_overlaps({"inner": inner, "bone": bone}, {"inner": "muscle", "bone": "bone"})
    assert "inner" not in new and "bone" in new
    assert res.objects["inner"].status == "removed"
    assert res.objects["inner"].volume_after_mm3 == 0.0


def test_object_cut_in_two_keeps_both_pieces():
    bar = box([-30, -3, -3], [30, 3, 3])
    slab = box([-2, -10, -10], [2, 10, 10])
    new, res = remove_overlaps({"bar": bar, "slab": slab}, {"bar": "muscle", "slab": "bone"})
    v, f = new["bar"]
    rec = res.objects["bar"]
    assert rec.status == "pieces" and rec.pieces == 2 and rec.dropped_pieces == 0
    topo = topology(f)
    assert topo.closed and topo.oriented and topo.components == 2
    expected = (solid(*bar) - solid(raw_offset(*slab, 1.0), slab[1])).volume()
    assert signed_volume(v, f) == pytest.approx(expected, rel=1e-9)
    assert signed_volume(v, f) < 36 * (60 - 4)  # the slab and more (the offset) are gone


def test_small_pieces_are_dropped_and_counted():
    bar = box([-30, -3, -3], [30, 3, 3])
    slab = box([-26, -10, -10], [-22, 10, 10])  # leaves a ~3 mm end piece (~100 mm3)
    new, res = remove_overlaps({"bar": bar, "slab": slab}, {"bar": "muscle", "slab": "bone"}, min_piece_volume=200.0)
    rec = res.objects["bar"]
    assert rec.status == "cut" and rec.pieces == 1 and rec.dropped_pieces == 1
    assert 50 < rec.dropped_volume_mm3 < 200
    v, f = new["bar"]
    assert topology(f).components == 1 and v[:, 0].min() > -22


def test_mesh_with_a_hole_falls_back_or_fails_clearly():
    holed_v, holed_f = sphere([0, 0, 0], 10.0)
    holed_f = holed_f[1:]  # manifold3d rejects an open surface
    bone = sphere([10, 0, 0], 4.0)
    new, res = remove_overlaps({"muscle": (holed_v, holed_f), "bone": bone}, {"muscle": "muscle", "bone": "bone"})
    (pair,) = res.pairs
    assert pair.method in ("region_growing", "failed")
    assert pair.volume_before_mm3 is None  # not measurable: manifold3d rejects the muscle
    if pair.method == "failed":
        assert "rejects muscle" in pair.error and res.objects["muscle"].status == "failed"
        assert len(res.failures) == 1
    else:
        v, f = new["muscle"]
        topo = topology(f)
        assert topo.closed and topo.oriented
        assert pair.volume_after_mm3 is not None and pair.volume_after_mm3 < 1e-6
        assert overlap_volume((v, f), bone) < 1e-6


def test_phantom_overlap_with_bone():
    from core.phantom import KNOWN, make_phantom

    ds = make_phantom()
    muscle, bone = KNOWN["overlap"]
    surfaces = {o.name: (o.vertices, o.faces) for o in ds.objects if o.name in (muscle, bone)}
    roles = {name: ds.get(name).role for name in surfaces}
    new, res = remove_overlaps(surfaces, roles)
    (pair,) = [p for p in res.pairs if (p.a, p.b) == (muscle, bone)]
    assert pair.volume_before_mm3 > 100.0
    assert pair.volume_after_mm3 == 0.0
    assert overlap_volume(new[muscle], surfaces[bone]) < 1e-6
    assert new[bone][0] is surfaces[bone][0]


@pytest.fixture(scope="module")
def knee():
    assert KNEE.exists(), "the real data in ../shared/data are missing"
    from core.dataset import load_manifest

    return load_manifest(KNEE)


def test_real_vasti_overlap(knee):
    names = ("vastus_intermedius_l", "vastus_lateralis_l")
    surfaces = {n: (knee.get(n).vertices, knee.get(n).faces) for n in names}
    new, res = remove_overlaps(surfaces, {n: "muscle" for n in names})
    (pair,) = res.pairs
    assert pair.a == "vastus_lateralis_l"  # the larger one is cut
    assert pair.volume_before_mm3 == pytest.approx(6.63, abs=0.05)
    assert pair.volume_after_mm3 == 0.0
    assert overlap_volume(new[pair.a], surfaces[pair.b]) < 1e-6
    topo = topology(new[pair.a][1])
    assert topo.closed and topo.oriented and topo.components == 1
    assert new[pair.b][0] is surfaces[pair.b][0]


def test_objects_subtract_independently_in_any_order_and_in_workers():
    """Each earlier object needs only the later ones' originals: running the jobs backwards, each in
    a worker process, gives the same result as running them here in order, the same arrays."""
    from core.phantom import make_phantom
    from core.workers import Worker, call_in_subprocess

    ds = make_phantom()
    surfaces = {o.name: (o.vertices, o.faces) for o in ds.objects}
    roles = {o.name: o.role for o in ds.objects}
    here, expected = remove_overlaps(surfaces, roles)
    assert expected.subtractions > 0

    def backwards_in_a_worker(function, jobs):
        with Worker() as worker:
            out = [call_in_subprocess(function, stage="overlaps", worker=worker, job=job) for job in reversed(jobs)]
        return out[::-1]

    there, result = remove_overlaps(surfaces, roles, run_each=backwards_in_a_worker)
    assert result.as_dict() == expected.as_dict()
    assert set(there) == set(here)
    # bit for bit, numbering included: manifold3d numbers a cut by what its solids went through
    # before (here the worker built the later objects' solids first), the stage by the geometry,
    # so that the cleanup and the tet mesher after it see the same surface in every run
    for name in here:
        (v1, f1), (v2, f2) = here[name], there[name]
        assert np.array_equal(v1, v2) and np.array_equal(f1, f2), name


def test_bone_inside_a_muscle_leaves_a_cavity():
    """Issue 17: the cavity the bone's offset leaves was dropped as a "piece" and the muscle
    written back solid. manifold3d re-measures the output: the muscle less the offset bone."""
    muscle = sphere([0, 0, 0], 20.0)
    bone = box([-5, -5, -5], [5, 5, 5])
    new, res = remove_overlaps({"muscle": muscle, "bone": bone}, {"muscle": "muscle", "bone": "bone"})
    record = res.objects["muscle"]
    assert record.status == "cut" and record.cavities == 1 and record.pieces == 1
    out = solid(*new["muscle"])
    assert out.status() == m3.Error.NoError
    expected = solid(*muscle) - solid(raw_offset(*bone, 1.0), bone[1])
    assert out.volume() == pytest.approx(expected.volume(), rel=1e-3)
    assert out.volume() < solid(*muscle).volume() - 1000.0  # the bone's 1000 mm^3 (and more) are gone
    assert overlap_volume(new["muscle"], bone) < 1e-6
    assert len(out.decompose()) == 2  # the outer shell and the cavity's
    assert record.volume_after_mm3 == pytest.approx(out.volume(), rel=1e-6)


def test_a_job_that_fails_in_its_worker_fails_that_object_only():
    """The Blender stage turns a worker's crash or limit into core.overlaps.failed_job: that object
    is reported failed and left out, the others are cut as usual."""
    from core.errors import SinewError
    from core.overlaps import failed_job
    from core.workers import Worker, call_in_subprocess

    surfaces = {
        "big": sphere([0, 0, 0], 10.0),
        "small": sphere([0, 0, -20], 5.0),  # the bone pokes into it
        "bone": box([-4, -4, -30], [4, 4, -6]),
    }
    roles = {"big": "muscle", "small": "muscle", "bone": "bone"}

    def in_a_worker(function, jobs):
        out = []
        with Worker() as worker:
            for job in jobs:
                try:  # the big muscle gets no time at all
                    out.append(
                        call_in_subprocess(
                            function,
                            stage="overlaps",
                            name=job["name"],
                            worker=worker,
                            timeout=0.0 if job["name"] == "big" else None,
                            job=job,
                        )
                    )
                except SinewError as err:
                    out.append(failed_job(job, err.message))
        return out

    new, res = remove_overlaps(surfaces, roles, run_each=in_a_worker)
    assert res.objects["big"].status == "failed" and "big" not in new
    assert res.objects["big"].error.startswith(
        "stopped after 0 s while running core.overlaps.subtract_later: the "
        "time limit per object (parameter worker_time_limit)"
    )
    assert res.objects["small"].status == "pieces" and overlap_volume(new["small"], surfaces["bone"]) < 1e-6
    assert res.objects["bone"].status == "unchanged"


def test_jobs_are_grouped_by_position_for_the_workers_with_about_equal_work(knee):
    """One group per worker process: neighbours together (they share the later solids a process
    builds), each group about half the work, biggest first, every job once."""
    from core.overlaps import job_groups
    from core.workers import job_size

    surfaces = {o.name: (o.vertices, o.faces) for o in knee.objects}
    roles = {o.name: o.role for o in knee.objects}
    jobs = []

    def here_keeping_the_jobs(function, given):
        jobs.extend(given)
        return [function(job) for job in given]

    remove_overlaps(surfaces, roles, run_each=here_keeping_the_jobs)
    groups = job_groups(jobs, 2)
    assert sorted(k for g in groups for k in g) == list(range(len(jobs)))
    size = [job_size(j) for j in jobs]
    work = [sum(size[k] for k in g) for g in groups]
    assert min(work) > 0.3 * sum(work)
    for g in groups:
        assert [size[k] for k in g] == sorted((size[k] for k in g), reverse=True)
    # cut along the scene's longest axis: every job of the first group lies below the second's
    axis = int(np.argmax(np.ptp(np.concatenate([j["vertices"] for j in jobs]), axis=0)))
    centre = [np.ptp(j["vertices"][:, axis]) / 2 + j["vertices"][:, axis].min() for j in jobs]
    assert max(centre[k] for k in groups[0]) <= min(centre[k] for k in groups[1])

    # neighbours together: each process meets fewer of the later objects than in size order
    def met(indices):
        return {jobs[k]["name"] for k in indices} | {b for k in indices for b, *_ in jobs[k]["later"]}

    by_size = sorted(range(len(jobs)), key=lambda k: -size[k])
    assert sum(len(met(g)) for g in groups) < len(met(by_size[0::2])) + len(met(by_size[1::2]))
    assert job_groups([], 2) == [[], []]
