import numpy as np
import pytest
import scipy.sparse as sp
from conftest import real_surface, subdivided_surface

from core.errors import SinewError
from core.mesh import signed_volume, topology, vertex_adjacency_matrix
from core.smooth import (
    IN_CACHE_FACES,
    OUT_OF_CACHE_FACTOR,
    expected_seconds,
    mat_vec_products,
    seconds_per_face_and_product,
    taubin_smooth,
    yardstick_surface,
)


def roughness(v, f):
    """Mean distance of each vertex from the centroid of its neighbours (an independent measure)."""
    adj = vertex_adjacency_matrix(f, len(v))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return float(np.linalg.norm(adj @ v / deg[:, None] - v, axis=1).mean())


@pytest.mark.parametrize("name", ["soleus_l", "vastus_lateralis_l"])
def test_real_muscles_keep_volume_within_half_percent(name):
    v, f = real_surface(name)
    out, result = taubin_smooth(v, f)
    assert out.shape == v.shape
    change = abs(signed_volume(out, f) / signed_volume(v, f) - 1)
    assert change < 0.005
    assert result.volume_change_percent == pytest.approx(100 * (signed_volume(out, f) / signed_volume(v, f) - 1))
    # vertex order kept: every vertex stays near where it was (a permutation would not)
    assert np.linalg.norm(out - v, axis=1).max() < 5.0
    assert result.warning is None


def test_coarse_object_shrinks_and_warns_with_plain_taubin():
    v, f = real_surface("popliteus_l")
    _, result = taubin_smooth(v, f, keep_volume=False)
    assert -6.0 < result.volume_change_percent < -2.0  # ~4 % with uniform weights
    assert result.warning and "volume changed" in result.warning
    _, result = taubin_smooth(v, f)  # the default gives the volume back
    assert abs(result.volume_change_percent) < 1e-6 and result.warning is None
    assert -6.0 < result.taubin_volume_change_percent < -2.0


def test_noise_is_removed_on_the_phantom(phantom):
    obj = phantom.get("tibialis_anterior")
    out, _ = taubin_smooth(obj.vertices, obj.faces)
    assert roughness(out, obj.faces) < 0.5 * roughness(obj.vertices, obj.faces)


def test_fixed_and_subset_vertices(phantom):
    obj = phantom.get("soleus")
    v, f = obj.vertices, obj.faces
    fixed = np.arange(0, len(v), 7)
    out, _ = taubin_smooth(v, f, iterations=20, fixed=fixed)
    assert np.array_equal(out[fixed], v[fixed])
    assert not np.array_equal(out, v)
    subset = np.flatnonzero(v[:, 2] < 200)
    out, result = taubin_smooth(v, f, iterations=20, subset=subset)
    untouched = np.setdiff1d(np.arange(len(v)), subset)
    assert np.array_equal(out[untouched], v[untouched])
    assert 0 < result.moved_vertices <= len(subset)


def test_zero_iterations_is_identity(phantom):
    obj = phantom.get("fibula")
    out, result = taubin_smooth(obj.vertices, obj.faces, iterations=0)
    assert np.array_equal(out, obj.vertices) and result.moved_vertices == 0


def test_one_step_matches_the_definition():
    """x + λ(mean - x) then x + μ(mean - x), computed by hand on a tetrahedron."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    out, _ = taubin_smooth(v, f, iterations=1, keep_volume=False)
    x = v.copy()
    for factor in (0.33, -0.331):
        mean = np.array([(x.sum(0) - x[i]) / 3 for i in range(4)])
        x = x + factor * (mean - x)
    assert np.allclose(out, x)


@pytest.mark.parametrize("iterations, every_vertex", [(1000, True), (10000, True), (20000, True), (1000, False)])
def test_chebyshev_series_matches_the_iterations(iterations, every_vertex):
    """The filter's Chebyshev series gives the vertices the 2N mat-vec steps give, written out
    here step by step with an independently built mean over the neighbours (also with every
    7th vertex fixed)."""
    v, f = real_surface("gemellus_inferior_l")
    fixed = np.zeros(len(v), bool) if every_vertex else np.arange(len(v)) % 7 == 0
    # 20000 iterations shrink this small muscle by 91 %: past the collapse check, which is not tested here
    out, _ = taubin_smooth(v, f, iterations=iterations, keep_volume=False, fixed=fixed, max_volume_change_percent=100)
    adj = vertex_adjacency_matrix(f, len(v))
    mean = sp.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    x = v.copy()
    for _ in range(iterations):
        for factor in (0.33, -0.331):
            x[~fixed] = (x + factor * (mean @ x - x))[~fixed]
    assert np.abs(out - x).max() < 1e-8 * np.ptp(v, axis=0).max()
    assert np.array_equal(out[fixed], v[fixed])
    assert np.abs(out - v).max() > 0.1  # it did smooth


@pytest.mark.parametrize("iterations", [20000, 100000])
def test_many_iterations_cost_a_few_hundred_products(iterations):
    """From N = 20000 the series' tail levels off at its own rounding (2-5e-14), above the
    absolute tolerance: it counts as converged there. Before, those N ran their 2N steps (20000
    on soleus_l: 15.8 s, against 0.16 s by the series, 1.6e-9 mm apart)."""
    assert mat_vec_products(0.33, -0.331, iterations, keep_volume=False) < 500


@pytest.mark.parametrize("kwargs", [dict(lam=0.5, mu=-0.4), dict(iterations=-1), dict(fixed=[10**6])])
def test_bad_parameters_raise_sinew_error(phantom, kwargs):
    obj = phantom.get("fibula")
    with pytest.raises(SinewError):
        taubin_smooth(obj.vertices, obj.faces, **kwargs)


def test_progress_rises_to_one_through_the_work_on_a_big_mesh():
    """The fractions a long smoothing reports (what the batch line and Blender's bar show) rise
    from near 0 to exactly 1, in many steps, and track the time spent: the half-way report comes
    neither in the first nor in the last fifth of the run."""
    import time

    v, f = subdivided_surface("soleus_l", 2)  # 455k triangles
    assert len(f) > 400_000
    times, fractions = [], []
    start = time.perf_counter()

    def progress(fraction):
        times.append(time.perf_counter() - start)
        fractions.append(fraction)

    out, result = taubin_smooth(v, f, progress=progress)
    total = time.perf_counter() - start
    fractions = np.array(fractions)
    assert len(fractions) >= 100  # one per product of the filter and per averaging step
    assert fractions[0] < 0.25 and fractions[-1] == 1.0
    assert np.all(np.diff(fractions) >= 0) and np.all((0 < fractions) & (fractions <= 1))
    half = times[int(np.searchsorted(fractions, 0.5))] / total
    assert 0.2 < half < 0.8, half
    # the same vertices as without a callback
    plain, _ = taubin_smooth(v, f)
    assert np.array_equal(out, plain) and result.keep_volume


def test_a_big_surface_smooths_the_same_whatever_its_vertex_order():
    """Above IN_CACHE_FACES the smoothing works on the surface in space order and gives the
    vertices back in the caller's: with the vertices and the faces shuffled, every vertex ends
    where it does in the subdivision's order, and fixed vertices stay exactly in place."""
    v, f = subdivided_surface("soleus_l", 2)  # 455k triangles
    assert len(f) > IN_CACHE_FACES
    rng = np.random.default_rng(3)
    shuffle = rng.permutation(len(v))
    position = np.empty_like(shuffle)
    position[shuffle] = np.arange(len(v))
    fixed = np.arange(0, len(v), 101)
    out, result = taubin_smooth(v, f, fixed=fixed)
    shuffled, _ = taubin_smooth(v[shuffle], position[f][rng.permutation(len(f))], fixed=position[fixed])
    assert np.abs(shuffled[position] - out).max() < 1e-9
    assert np.array_equal(out[fixed], v[fixed])
    moved = np.linalg.norm(out - v, axis=1)
    assert moved.max() < 5.0 and result.moved_vertices > 0.9 * len(v)


def test_progress_of_the_step_by_step_iterations_and_of_plain_taubin():
    """Few iterations run step by step and plain Taubin skips the give-back: both still report
    increasing fractions ending at 1."""
    v, f = real_surface("popliteus_l")
    for options in ({"iterations": 10}, {"keep_volume": False}):
        fractions = []
        taubin_smooth(v, f, progress=fractions.append, **options)
        assert len(fractions) > 5 and fractions[-1] == 1.0 and np.all(np.diff(fractions) >= 0), options


def test_the_time_estimates_yardstick_is_a_closed_torus_smoothed_without_a_warning():
    v, f = yardstick_surface()
    topo = topology(f)
    assert topo.closed and topo.oriented and topo.components == 1 and len(f) == 16_200
    # a torus of radii 20 and 8: volume 2 pi^2 R r^2, less what the flat facets cut off
    assert signed_volume(v, f) == pytest.approx(2 * np.pi**2 * 20 * 8**2, rel=0.01)
    _, result = taubin_smooth(v, f)
    assert result.warning is None
    assert 1e-10 < seconds_per_face_and_product() < 1e-6


def test_the_time_estimate_shares_surfaces_out_over_the_workers_the_largest_alone_at_least():
    defaults = (0.33, -0.331, 1000, True)
    small, big = [20_000] * 8, [4 * IN_CACHE_FACES]
    # at one speed of the machine (the stage measures it once per estimate)
    unit = seconds_per_face_and_product()
    one, two = (expected_seconds(small, *defaults, workers, unit=unit) for workers in (1, 2))
    assert two == pytest.approx(one / 2)
    alone = expected_seconds(big, *defaults, 1, unit=unit)
    assert expected_seconds(big, *defaults, 4, unit=unit) == alone  # one surface cannot be shared out
    # a surface out of the cache costs more per triangle than small ones of the same total
    pieces = expected_seconds([IN_CACHE_FACES // 4] * 16, *defaults, 1, unit=unit)
    assert alone == pytest.approx(OUT_OF_CACHE_FACTOR * pieces)
    with_serial = expected_seconds(small, *defaults, 2, serial_products=1000, unit=unit)
    assert with_serial == pytest.approx(two + unit * 1000 * sum(small))
    # measured anew: the same within the machine's noise
    assert 0.3 < expected_seconds(small, *defaults, 2) / two < 3
    assert expected_seconds([], *defaults) == 0.0
