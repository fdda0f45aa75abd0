"""The FE model of the real lower leg and knee (core stages chained as the batch run chains them,
coarse sizing, tests/fe_pipeline.py): every neighbouring pair within the interface distance has
an interface, every muscle's fibres run from origin to insertion, meshio and VTK read the .vtu
with the fibres, and both solvers end normally with the interfaces and fibres active."""

import subprocess

import numpy as np
import pytest

from core.export_calculix import write_inp
from core.export_febio import write_feb
from core.export_vtu import write_vtu
from core.interfaces import boundary_of, point_triangle_distance
from core.tetmesh import gmsh_unavailable, tet_volumes
from tests.ccx import read_frd_displacements
from tests.core.test_export import run_ccx
from tests.core.test_fe_interfaces import FEBIO, _ccx_forces
from tests.fe_pipeline import SCENES, build

pytestmark = pytest.mark.skipif(gmsh_unavailable() is not None, reason=f"gmsh: {gmsh_unavailable()}")
#: coarse enough for FEBio's skyline solver; 300 smoothing iterations (the shape, not the noise, is
#: what the FE model needs here)
COARSE = {
    "muscle_facet_size": 15.0,
    "muscle_facet_distance": 2.0,
    "muscle_cell_size": 12.0,
    "bone_facet_size": 25.0,
    "bone_facet_distance": 3.0,
    "smooth_iterations": 300,
}


@pytest.fixture(scope="module", params=["vhf_lower_leg_l", "vhf_knee_l"])
def scene(request, tmp_path_factory):
    manifest = SCENES / f"{request.param}.json"
    assert manifest.exists(), "the real data in ../shared/data are missing"
    model, record, warnings, params = build(manifest, COARSE)
    out = tmp_path_factory.mktemp(request.param)
    files = {
        "feb": write_feb(out / "model.feb", model),
        "inp": write_inp(out / "model.inp", model),
        "vtu": write_vtu(out / "model.vtu", model),
    }
    return request.param, model, record, warnings, params, out, files


def test_every_neighbouring_pair_within_the_distance_has_an_interface(scene):
    name, model, record, _, params, _, _ = scene
    distance = params["interface_distance"]
    pairs = {frozenset((f.primary.part, f.secondary.part)) for f in model.interfaces}
    bounds = {p.name: boundary_of(p.nodes, p.tets, p.role) for p in model.parts}
    # brute force: the smallest centroid-to-triangle distance between the two boundaries
    missing = []
    for i, a in enumerate(model.parts):
        for b in model.parts[i + 1 :]:
            if a.role == "bone" and b.role == "bone":
                continue
            ba, bb = bounds[a.name], bounds[b.name]
            if ((ba.lo - distance > bb.hi) | (bb.lo - distance > ba.hi)).any():
                continue
            near = np.linalg.norm(ba.centroids[:, None] - bb.centroids[None], axis=2) < distance + bb.reach
            rows, cols = np.nonzero(near)
            if not len(rows):
                continue
            d = point_triangle_distance(ba.centroids[rows], bb.corners[cols])
            facing = np.einsum("ij,ij->i", ba.normals[rows], bb.normals[cols]) < -0.5
            if ((d <= distance) & facing).sum() >= 3 and frozenset((a.name, b.name)) not in pairs:
                missing.append((a.name, b.name))
    assert not missing
    assert len(pairs) >= (10 if name == "vhf_lower_leg_l" else 5)
    for entry in record["interfaces"]:
        assert entry["primary_area_mm2"] > 0 and entry["secondary_area_mm2"] > 0
        assert entry["gap_mm"] <= distance


def test_each_muscles_fibres_run_from_origin_to_insertion(scene):
    name, model, record, _, _, _, _ = scene
    muscles = [p.name for p in model.parts if p.role == "muscle"]
    assert sorted(record["fibres"]) == sorted(muscles)
    for muscle, entry in record["fibres"].items():
        assert entry["towards_insertion"] > 0.95, (muscle, entry)
        assert entry["mean_angle_deg"] < 45.0, (muscle, entry)
    if name == "vhf_lower_leg_l":
        soleus = record["fibres"]["soleus_l"]
        assert soleus["origin"] == ["attachment:tibia_l", "attachment:fibula_l"]
        assert sorted(soleus["insertion"]) == ["attachment:calcaneus_l", "tendon"]


def test_attachments_are_counted_and_the_generated_tendons_bind_their_end_caps(scene):
    name, model, record, warnings, params, _, _ = scene
    for part, bones in record["attachments"].items():
        for bone, counts in bones.items():
            assert counts["nodes"] >= counts["nodes_in_hull"] >= 3
            weak = counts["nodes"] < params["attachment_min_nodes"]
            assert weak == any(w.startswith(f"{part}: its attachment to {bone} ") for w in warnings)
    if name == "vhf_lower_leg_l":
        for muscle in ("soleus_l", "gastrocnemius_medial_head_l", "gastrocnemius_lateral_head_l"):
            cap = record["attachments"][muscle]["calcaneus_l"]
            assert cap["nodes"] > cap["nodes_in_hull"]


def test_meshio_and_vtk_read_the_fibres(scene):
    meshio = pytest.importorskip("meshio", reason="meshio not installed")
    _, model, _, _, _, out, files = scene
    mesh = meshio.read(out / "model.vtu")
    fibre = mesh.cell_data["fibre"][0]
    assert fibre.shape == (files["vtu"].elements, 3)
    muscles = [i for i, p in enumerate(model.parts) if p.role == "muscle"]
    mine = np.isin(mesh.cell_data["object_id"][0], muscles)
    assert np.allclose(np.linalg.norm(fibre[mine], axis=1), 1.0)
    assert (fibre[~mine] == 0).all()
    pytest.importorskip("vtkmodules", reason="vtk not installed")
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridReader

    reader = vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(out / "model.vtu"))
    reader.Update()
    assert np.array_equal(vtk_to_numpy(reader.GetOutput().GetCellData().GetArray("fibre")), fibre)


def test_calculix_solves_the_knee_in_both_steps_with_contact_and_ties(scene):
    """The knee: cartilages and ligaments tied to their bones, the popliteus sliding on the tibia,
    sliding between the cartilages; step 2 moves the fibula 2 mm down and the lateral collateral
    ligament, tied to it alone, follows it. (The lower leg: with muscle-muscle contact ccx did not
    converge within 10 min here -- the gastrocnemius heads, held by their 4 tendon-cap nodes, fall
    onto the soleus; with muscle-bone contact only it solved both steps in 218 s, too long for
    this test; with muscle-muscle ties instead, 330 s.)"""
    name, model, _, _, _, out, files = scene
    if name != "vhf_knee_l":
        pytest.skip("the lower leg's contact solve takes minutes here (see the docstring)")
    assert "equation solver SPOOLES" in " ".join(files["inp"].notes)
    proc = run_ccx(out, "model")
    assert proc.returncode == 0 and "*ERROR" not in proc.stdout, proc.stdout[-3000:]
    assert "STEP            2" in proc.stdout
    forces = _ccx_forces(out / "model.dat")
    assert max(forces) == pytest.approx(2.0) and any(abs(t - 1.0) < 1e-9 for t in forces)
    bone, displacement = model.bone_step
    disp = read_frd_displacements(out / "model.frd")
    written = list(files["inp"].parts)  # in the file's order
    start = {n: 1 + sum(files["inp"].parts[m]["nodes"] for m in written[: written.index(n)]) for n in written}

    def moved(part):
        return np.array([disp[k] for k in range(start[part], start[part] + files["inp"].parts[part]["nodes"])])

    assert np.allclose(moved(bone), displacement, atol=1e-9)  # step 2 moved the bone as prescribed
    tied_only = [
        p.name
        for p in model.parts
        if p.soft
        and not p.attachments
        and p.name in written
        and {f.secondary.part for f in model.interfaces if f.kind == "tied" and f.primary.part == p.name} == {bone}
    ]
    assert tied_only == ["ligament_lcl_l"]
    assert moved("ligament_lcl_l").mean(axis=0) == pytest.approx(displacement, abs=0.1)
    assert np.isfinite(np.array(list(disp.values()))).all()


def _febio_nodes(path):
    """{time: (n, 3) ux, uy, uz} from a node_data log file (rows: node id, ux, uy, uz)."""
    out, time, rows = {}, None, []
    for line in path.read_text().splitlines():
        if line.startswith("*Time"):
            time = float(line.split("=")[1])
            rows = out[time] = []
        elif line and not line.startswith("*"):
            rows.append([float(x) for x in line.split()[1:]])
    return {t: np.array(r) for t, r in out.items()}


@pytest.mark.slow
@pytest.mark.skipif(not FEBIO.exists(), reason="FEBio is not in ../shared/tools/febio")
def test_febio_solves_the_knee_in_both_steps_with_ties_contact_and_fibres(scene):
    """The knee in FEBio with default interfaces and fibres: the ties keep the gap they start with
    (gap_offset) at a penalty of 0.5 E / h; gravity sags the soft tissue by a plausible amount, and
    step 2 moves the fibula 2 mm down with the lateral collateral ligament tied to it."""
    name, model, _, _, _, out, files = scene
    if name != "vhf_knee_l":
        pytest.skip("the lower leg: see test_calculix_solves_the_knee_in_both_steps_with_contact_and_ties")
    text = (out / "model.feb").read_text()
    assert text.count('type="tied-facet-on-facet"') >= 5 and text.count('type="sliding-elastic"') >= 2
    # the femoral cartilage's femur is not in the data: its ties (to the patella, at most the
    # tibia) cover about 1 % of it, it is left out and named, and the rest solves without retries
    assert "cartilage_femur_distal_l" not in files["feb"].parts
    assert "cartilage_femur_distal_l (tied to patella_l" in text and "which is not in the model" in text
    proc = subprocess.run(
        [str(FEBIO), "-i", "model.feb", "-silent"], cwd=out, capture_output=True, text=True, timeout=900
    )
    log = (out / "model.log").read_text(errors="replace")
    assert "N O R M A L   T E R M I N A T I O N" in log, (proc.stdout + log)[-3000:]
    assert "negative jacobian" not in log.lower()
    u = _febio_nodes(out / "model_nodes.txt")
    # no accepted state inverts a tet (FEBio rejects a trial iterate with negative jacobians and
    # retries the step smaller), checked on FEBio's own node output
    written = list(files["feb"].parts)
    start = {n: sum(files["feb"].parts[m]["nodes"] for m in written[: written.index(n)]) for n in written}
    for time, displacement in u.items():
        for part in model.parts:
            if part.name in start:
                assert files["feb"].parts[part.name]["nodes"] == len(part.nodes)
                moved = part.nodes + displacement[start[part.name] : start[part.name] + len(part.nodes)]
                assert (tet_volumes(moved, part.tets) > 0).all(), (part.name, time)
    assert max(u) == pytest.approx(2.0)
    after_gravity = u[min((t for t in u if t >= 1.0 - 1e-9), key=lambda t: abs(t - 1.0))]
    sag = np.linalg.norm(after_gravity, axis=1)
    assert np.isfinite(sag).all() and 1e-3 < sag.max() < 50.0
    lcl = slice(start["ligament_lcl_l"], start["ligament_lcl_l"] + files["feb"].parts["ligament_lcl_l"]["nodes"])
    bone, displacement = model.bone_step
    step = u[max(u)][lcl] - after_gravity[lcl]
    assert step.mean(axis=0) == pytest.approx(displacement, abs=0.2)  # the ligament followed the fibula
    assert np.abs(u[max(u)]).max() < 50.0
