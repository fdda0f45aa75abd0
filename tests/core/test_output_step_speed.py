"""The output step's faster paths give what the plain ones give: the same numbers, bit for bit
(the whole left leg's three FE files were byte-identical before and after; see README)."""

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg
from scipy.spatial import cKDTree

from core import fe_model
from core.export_calculix import write_inp
from core.export_febio import write_feb
from core.export_files import WRITERS, write_file, write_files
from core.export_vtu import write_vtu
from core.fe_model import configure
from core.fibres import _conjugate_gradients, _gradients, muscle_ends
from core.interfaces import _Grid, boundary_of
from core.parameters import validated
from core.workers import Worker
from tests.core.test_fe_interfaces import columns


def test_own_conjugate_gradients_give_scipys_values_bit_for_bit():
    model = columns()
    muscle = model.get("m1")
    nodes, tets = muscle.nodes, muscle.tets
    g, vol = _gradients(nodes, tets)
    ke = vol[:, None, None] * np.einsum("kia,kja->kij", g, g)
    n = len(nodes)
    k = sp.csr_matrix((ke.ravel(), (np.repeat(tets, 4, axis=1).ravel(), np.tile(tets, (1, 4)).ravel())), (n, n))
    origin, insertion, _, _ = muscle_ends(nodes, tets, muscle.node_sets, np.array([0.0, 0.0, 1.0]))
    free = np.setdiff1d(np.arange(n), np.concatenate([origin, insertion]))
    u = np.zeros(n)
    u[insertion] = 1.0
    kff = k[free][:, free].tocsr()
    rhs = -(k[free] @ u)
    diagonal = kff.diagonal()
    expected, info = cg(kff, rhs, M=sp.diags(1.0 / diagonal), rtol=1e-10, maxiter=10 * len(free))
    got, own_info = _conjugate_gradients(kff, rhs, 1.0 / diagonal, 1e-10, 10 * len(free))
    assert info == own_info == 0
    assert np.array_equal(got, expected)
    assert 0.0 < got.min() and got.max() < 1.0  # a real solve: between the two ends' values


def test_the_grid_keeps_every_face_that_can_come_within_the_distance():
    rng = np.random.default_rng(3)
    model = columns()
    bounds = [boundary_of(p.nodes + rng.normal(0, 0.3, p.nodes.shape), p.tets, p.role) for p in model.parts]
    distance = 2.0
    grid = _Grid(bounds, distance)
    for i, src in enumerate(bounds):
        for j, dst in enumerate(bounds):
            if i == j:
                continue
            near = cKDTree(dst.centroids).query(src.centroids, distance_upper_bound=distance + dst.reach)[0]
            needed = np.flatnonzero(np.isfinite(near))
            kept = grid.candidates(i, j)
            assert np.isin(needed, kept).all()
    # the muscle columns 1 mm apart: faces of each near the other; the tibia block far above the
    # cartilage block: none
    assert len(grid.candidates(2, 3)) and len(grid.candidates(3, 2))
    assert not len(grid.candidates(0, 4)) and not len(grid.candidates(4, 0))


def test_files_written_together_are_the_files_written_one_by_one(tmp_path):
    model = columns()
    configure(model, validated({"muscle_material": "trans iso Mooney-Rivlin"}))
    writers = {"feb": write_feb, "inp": write_inp, "vtu": write_vtu}
    alone = {fmt: w(tmp_path / f"alone.{fmt}", model).as_dict() for fmt, w in writers.items()}
    alone_bytes = {fmt: (tmp_path / f"alone.{fmt}").read_bytes() for fmt in writers}
    with fe_model.writing_files():
        together = {fmt: w(tmp_path / f"alone.{fmt}", model).as_dict() for fmt, w in writers.items()}
        assert fe_model._shared  # the checks and summaries were shared
    assert fe_model._shared is None
    assert together == alone
    assert {fmt: (tmp_path / f"alone.{fmt}").read_bytes() for fmt in writers} == alone_bytes
    assert alone["vtu"]["parts"]["m1"]["elements"] == len(model.get("m1").tets)


def test_files_written_in_a_worker_are_the_files_written_here_and_a_failure_is_one_line(tmp_path):
    model = columns()
    configure(model, validated({}))
    (tmp_path / "here").mkdir()
    (tmp_path / "worker").mkdir()
    here = {fmt: write_file(model, tmp_path / "here" / f"m.{fmt}", fmt, "calculix").as_dict() for fmt in WRITERS}
    paths = {fmt: str(tmp_path / "worker" / f"m.{fmt}") for fmt in WRITERS}
    (tmp_path / "a-file").write_text("")
    paths["vtu"] = str(tmp_path / "a-file" / "m.vtu")  # cannot be written
    with Worker() as worker:
        written = worker.call(write_files, stage="export", model=model, paths=paths, inp_flavour="calculix")
    for fmt in ("feb", "inp"):
        assert {**written[fmt].as_dict(), "path": ""} == {**here[fmt], "path": ""}
        assert (tmp_path / "worker" / f"m.{fmt}").read_bytes() == (tmp_path / "here" / f"m.{fmt}").read_bytes()
    assert isinstance(written["vtu"], str) and "\n" not in written["vtu"] and "m.vtu" in written["vtu"]
    assert (tmp_path / "a-file").read_text() == ""
