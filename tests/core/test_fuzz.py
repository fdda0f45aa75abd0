"""Property tests (hypothesis) of every core stage on random closed and broken meshes (issue 8):
the only exception is SinewError; what a stage reports as done is closed and oriented (checked
here with independent code, not the stage's own record); tets are positive. Plus the faults the
worker process must contain (native crash, timeout) and a 2M-triangle smoothing run.

Small meshes and few, derandomized examples keep this under a minute.
"""

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from bad_inputs import icosphere

from core import hulls, overlaps, self_intersections, smooth, tendons, tetmesh, workers  # noqa: E402
from core.errors import SinewError  # noqa: E402

FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
FEW = settings(FUZZ, max_examples=15)


# --- independent checks --------------------------------------------------------------------


def closed_and_oriented(faces):
    """Every undirected edge used exactly twice, once each way (no shared code with core.mesh)."""
    f = np.asarray(faces)
    directed = {}
    for a, b, c in f.tolist():
        for e in ((a, b), (b, c), (c, a)):
            directed[e] = directed.get(e, 0) + 1
    return len(f) > 0 and all(n == 1 and directed.get((b, a)) == 1 for (a, b), n in directed.items())


def enclosed_volume(v, f):
    p = np.asarray(v)[np.asarray(f)]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


# --- random meshes -------------------------------------------------------------------------


@st.composite
def closed_meshes(draw, max_subdivisions=2):
    """A perturbed icosphere: smooth bumps up to 3D noise large enough to fold it over itself."""
    v, f = icosphere(radius=draw(st.floats(2.0, 30.0)), subdivisions=draw(st.integers(0, max_subdivisions)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    edge = np.linalg.norm(v[f[0, 0]] - v[f[0, 1]])
    noise = draw(st.sampled_from([0.0, 0.1, 0.4, 1.5]))
    v = v + noise * edge * rng.normal(size=v.shape)
    v = v * draw(st.sampled_from([(1, 1, 1), (3, 1, 0.5), (1, 0.05, 1)]))  # incl. a nearly flat one
    return v + rng.uniform(-500, 500, 3), f


def _drop_faces(v, f, rng):
    return v, np.delete(f, rng.choice(len(f), size=max(1, len(f) // 20), replace=False), axis=0)


def _flip_faces(v, f, rng):
    f = f.copy()
    pick = rng.random(len(f)) < 0.3
    f[pick] = f[pick][:, ::-1]
    return v, f


def _invert(v, f, rng):
    return v, f[:, ::-1].copy()


def _duplicate_faces(v, f, rng):
    pick = f[rng.choice(len(f), size=3)]
    return v, np.vstack([f, pick, pick[:, ::-1]])


def _fin(v, f, rng):
    a, b = f[0, 0], f[0, 1]
    return np.vstack([v, v[a] + v[b] - v[f[0, 2]]]), np.vstack([f, [[a, b, len(v)]]])


def _loose_vertices(v, f, rng):
    return np.vstack([v, v[:3] + 1.0]), f


def _second_shell(v, f, rng):
    shift = np.ptp(v, axis=0) * rng.uniform(0.3, 1.5, 3)  # sometimes overlapping, sometimes apart
    return np.vstack([v, v + shift]), np.vstack([f, f + len(v)])


def _collapse(v, f, rng):
    """Zero-length edges and zero-area faces: some vertices moved onto a neighbour."""
    v = v.copy()
    faces = f[rng.choice(len(f), size=max(1, len(f) // 10))]
    v[faces[:, 0]] = v[faces[:, 1]]
    return v, f


def _non_finite(v, f, rng):
    v = v.copy()
    v[rng.integers(len(v)), rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
    return v, f


def _bad_index(v, f, rng):
    f = f.copy()
    f[rng.integers(len(f)), rng.integers(3)] = rng.choice([-1, len(v), len(v) + 7])
    return v, f


def _only_slivers(v, f, rng):
    return v, np.vstack([f[:4], f[:4, ::-1]])


# repairable defects several times over, input errors (rejected by validation) once
MUTATIONS = 3 * [
    _drop_faces,
    _flip_faces,
    _invert,
    _duplicate_faces,
    _fin,
    _loose_vertices,
    _second_shell,
    _collapse,
] + [_non_finite, _bad_index, _only_slivers]


@st.composite
def broken_meshes(draw, max_subdivisions=2):
    v, f = draw(closed_meshes(max_subdivisions))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    for mutate in draw(st.lists(st.sampled_from(MUTATIONS), min_size=1, max_size=3)):
        v, f = mutate(v, f, rng)
    return v, f


any_meshes = st.one_of(closed_meshes(), broken_meshes())


def run(stage_call):
    """The stage's result, or None when it raised SinewError (anything else fails the test)."""
    try:
        out = stage_call()
    except SinewError as err:
        assert str(err) and "\n" not in str(err)
        event(f"SinewError: {err.message[:40]}")
        return None
    event("done")
    return out


# --- the stages ----------------------------------------------------------------------------


@FUZZ
@given(any_meshes, st.integers(0, 30))
def test_smooth(mesh, iterations):
    v, f = mesh
    out = run(lambda: smooth.taubin_smooth(v, f, iterations=iterations))
    if out is not None:
        new_v, result = out
        assert new_v.shape == np.asarray(v).shape and np.isfinite(new_v).all()
        assert result.vertices == len(v) and result.faces == len(f)


@FUZZ
@given(any_meshes)
def test_self_intersections(mesh):
    v, f = mesh
    out = run(lambda: self_intersections.remove_self_intersections(v, f))
    if out is not None:
        new_v, new_f, result = out
        assert closed_and_oriented(new_f)
        assert np.isfinite(new_v).all() and new_f.max() < len(new_v)
        assert enclosed_volume(new_v, new_f) > 0
        assert len(self_intersections.find_self_intersections(new_v, new_f)) == 0 == result.pairs_after


@FUZZ
@given(any_meshes, any_meshes, st.sampled_from(["muscle", "bone"]), st.floats(0.0, 3.0))
def test_overlaps(mesh_a, mesh_b, role_b, offset):
    (va, fa), (vb, fb) = mesh_a, mesh_b
    vb = (
        np.asarray(vb)
        - np.nanmean(np.where(np.isfinite(vb), vb, np.nan), axis=0)
        + np.nanmean(np.where(np.isfinite(va), va, np.nan), axis=0)
    )  # make them meet
    out = run(
        lambda: overlaps.remove_overlaps({"a": (va, fa), "b": (vb, fb)}, {"a": "muscle", "b": role_b}, offset=offset)
    )
    if out is not None:
        surfaces, result = out
        for name, state in result.objects.items():
            if state.status in ("cut", "pieces"):
                assert closed_and_oriented(surfaces[name][1]), (name, state)
                assert enclosed_volume(*surfaces[name]) > 0
            elif state.status == "removed":
                assert name not in surfaces


@FUZZ
@given(closed_meshes(), st.data())
def test_hulls(mesh, data):
    v, f = mesh
    idx = data.draw(st.lists(st.integers(0, len(v) - 1), max_size=12))
    if data.draw(st.integers(0, 9)) == 0:
        idx.append(data.draw(st.sampled_from([-1, len(v)])))
    grow = data.draw(st.sampled_from([0.0, 0.5, -1.0]))
    out = run(lambda: hulls.region_hull(v, idx, grow=grow))
    if out is not None:
        hv, hf = out
        assert closed_and_oriented(hf) and enclosed_volume(hv, hf) > 0
        assert hulls.points_inside(hv, hf, v[np.unique(idx)]).all()


@FEW
@given(any_meshes, st.floats(-60.0, 40.0), st.floats(20.0, 80.0))
def test_tendons(mesh, below, theta):
    v, f = mesh
    finite = np.asarray(v)[np.isfinite(v).all(axis=1)]
    foot = (finite[:, 2].min() if len(finite) else 0.0) + below
    out = run(
        lambda: tendons.generate_tendon(
            v, f, foot_top_height=foot, superior=(0, 0, 1), theta_deg=theta, smooth_iterations=5
        )
    )
    if out is not None:
        new_v, new_f, result = out
        assert closed_and_oriented(new_f) and np.isfinite(new_v).all()
        if result.status == "generated":
            assert new_v[:, 2].min() == pytest.approx(foot, abs=1.0)


TINY = tetmesh.Sizing(facet_size=4.0, facet_distance=0.5, cell_radius_edge=2.0, cell_size=4.0)


@FEW
@given(
    st.one_of(closed_meshes(max_subdivisions=1), closed_meshes(max_subdivisions=1), broken_meshes(max_subdivisions=1))
)
@pytest.mark.parametrize(
    "backend",
    [
        pytest.param(
            "gmsh", marks=pytest.mark.skipif(tetmesh.gmsh_unavailable() is not None, reason="gmsh unavailable")
        ),
        pytest.param("cgal", marks=pytest.mark.skipif(not tetmesh.cgal_available(), reason="cgal not installed")),
    ],
)
def test_tetmesh_clean_surface_backends(backend, mesh):
    v, f = mesh
    scale = np.ptp(np.asarray(v)[np.isfinite(v).all(axis=1)], axis=0).max(initial=1.0) / 20.0
    sizing = tetmesh.Sizing(
        facet_size=4.0 * scale, facet_distance=0.5 * scale, cell_radius_edge=2.0, cell_size=4.0 * scale
    )
    out = run(lambda: tetmesh.tetrahedralize(v, f, sizing=sizing, backend=backend))
    if out is not None:
        nodes, tets, result = out
        p = nodes[tets]
        volume = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
        assert (volume > 0).all() and result.inverted == 0
        assert len(np.unique(tets)) == len(nodes)


def test_tetmesh_meshes_every_shell():
    """CGAL Mesh_3 alone left one of two disjoint spheres without tets; the default mesher must not."""
    a = icosphere(8.0, 2, centre=(0, -15, 0))
    b = icosphere(5.0, 2, centre=(0, 15, 0))
    c = icosphere(3.0, 2, centre=(0, -15, 0))  # a cavity inside a
    v = np.vstack([a[0], b[0], c[0]])
    f = np.vstack([a[1], b[1] + len(a[0]), c[1][:, ::-1] + len(a[0]) + len(b[0])])
    nodes, tets, result = tetmesh.tetrahedralize(v, f, sizing=TINY)
    centroid = nodes[tets].mean(axis=1)
    assert (centroid[:, 1] > 0).sum() > 10 and (centroid[:, 1] < 0).sum() > 10
    assert not (np.linalg.norm(centroid - (0, -15, 0), axis=1) < 2.5).any()  # the cavity stays empty
    exact = 4 / 3 * np.pi * (8**3 + 5**3 - 3**3)
    assert 0.8 * exact < result.volume_mm3 < exact


# --- faults in the worker process ----------------------------------------------------------


def test_native_crash_in_worker_is_a_sinew_error():
    import faulthandler

    with pytest.raises(
        SinewError,
        match=r"object 'm', stage tetmesh: worker process crashed \(SIGSEGV: "
        r"segmentation fault.*\) while running faulthandler._sigsegv",
    ):
        workers.call_in_subprocess(faulthandler._sigsegv, stage="tetmesh", name="m")
    with pytest.raises(SinewError, match=r"object 'm', stage smooth: worker process crashed \(SIGABRT"):
        workers.call_in_subprocess(os.abort, stage="smooth", name="m")


def test_mesher_timeout_kills_the_worker():
    v, f = icosphere(10.0, 3)
    with pytest.raises(
        SinewError,
        match=r"object 'slow', stage tetmesh: stopped after 0.5 s while "
        r"tetrahedralizing 1280 triangles \(backend tetwild\): the time limit per "
        r"object \(parameter worker_time_limit\)",
    ):
        tetmesh.tetrahedralize_in_subprocess(
            v,
            f,
            sizing=tetmesh.MUSCLE_SIZING,
            backend="tetwild",
            name="slow",
            tetwild_options={"edge_length_abs": 0.2},
            timeout=0.5,
        )
    children = [int(p) for p in os.listdir("/proc") if p.isdigit() and _parent(p) == os.getpid()]
    assert not [c for c in children if b"sinew_worker_" in Path(f"/proc/{c}/cmdline").read_bytes()]


def _parent(pid):
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def test_mesher_error_in_worker_is_a_sinew_error():
    v, f = icosphere(10.0, 1)
    with pytest.raises(SinewError, match=r"object 'm', stage tetmesh: gmsh needs a clean closed surface"):
        tetmesh.tetrahedralize_in_subprocess(v, f[1:], sizing=TINY, backend="gmsh", name="m")
    with pytest.raises(SinewError, match=r"object 'm', stage tetmesh: unknown tetwild option"):
        tetmesh.tetrahedralize_in_subprocess(
            v, f, sizing=TINY, backend="tetwild", name="m", tetwild_options={"no_such_option": 1}
        )


# --- a huge mesh -----------------------------------------------------------------------------


def torus(n_major, n_minor, major=200.0, minor=60.0):
    """Closed torus of ``2 * n_major * n_minor`` triangles, built without Python loops."""
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a, b = 2 * np.pi * i / n_major, 2 * np.pi * j / n_minor
    v = np.stack(
        [(major + minor * np.cos(b)) * np.cos(a), (major + minor * np.cos(b)) * np.sin(a), minor * np.sin(b)], axis=-1
    ).reshape(-1, 3)
    k = (i * n_minor + j).ravel()
    right = (((i + 1) % n_major) * n_minor + j).ravel()
    up = (i * n_minor + (j + 1) % n_minor).ravel()
    diag = (((i + 1) % n_major) * n_minor + (j + 1) % n_minor).ravel()
    return v, np.concatenate([np.stack([k, right, diag], 1), np.stack([k, diag, up], 1)])


def test_two_million_triangles_smooth_in_bounded_memory():
    import time
    import tracemalloc

    v, f = torus(1000, 1000)
    assert len(f) == 2_000_000
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    start = time.perf_counter()
    try:
        new_v, result = smooth.taubin_smooth(v, f, iterations=10)
        seconds = time.perf_counter() - start
        grown = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.vertices == 1_000_000 and result.faces == 2_000_000  # the record tells the size...
    assert 0 < result.seconds <= seconds  # ... and the time it took
    assert abs(result.volume_change_percent) < 0.1
    # the peak grows by well under a gigabyte: ~14x the input arrays (vertices 24 MB, faces 48 MB)
    assert grown < 1.0e9, f"peak memory grew by {grown / 1e6:.0f} MB"
    print(f"2M triangles, 10 iterations: {seconds:.1f} s, peak +{grown / 1e6:.0f} MB")
