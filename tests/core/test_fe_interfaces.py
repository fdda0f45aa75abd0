"""Interfaces between neighbours, attachment strength, fibres and the two load steps on a model
built to have each case, checked by the solvers (ccx, FEBio) against the analytic stretch:

- two muscle columns hanging from a bone block (``tibia``) 1 mm apart (sliding); the first is
  also attached to a lower bone (``calcaneus``) through its 10 mm tendon;
- a cartilage block 1 mm above the calcaneus with no attachment (tied to it, so held) and 1 mm
  below the second column (sliding).

Step 2 moves the calcaneus 2 mm down: the first column (E along its fibres = muscle E + fibre
modulus) pulls on it with E A d / L, L the muscle part above the stiff tendon."""

import pickle
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from core.export_calculix import write_inp
from core.export_febio import write_feb
from core.export_vtu import write_vtu
from core.fe_model import MATERIALS, FEModel, Part, configure, model_fibres, model_interfaces
from core.fibres import fibre_lines, muscle_ends, muscle_fibres
from core.interfaces import find_interfaces
from core.parameters import validated
from tests.ccx import read_frd_displacements
from tests.core.test_export import box_tets, run_ccx

FEBIO = Path(__file__).resolve().parents[2].parent / "shared" / "tools" / "febio" / "bin" / "febio4"
MUSCLE_LENGTH = 95.0  # the first column's muscle above its 10 mm tendon
AREA = 100.0
STEP_MM = 2.0


def columns(bottom_nodes=None, top2=None):
    a_n, a_t = box_tets((3, 1, 1), (30.0, 10.0, 10.0), (0.0, 0.0, 100.0))
    b_n, b_t = box_tets((3, 1, 1), (30.0, 10.0, 15.0), (0.0, 0.0, -20.0))
    m1_n, m1_t = box_tets((3, 3, 21), (10.0, 10.0, 105.0), (0.0, 0.0, -5.0))
    m2_n, m2_t = box_tets((3, 3, 20), (10.0, 10.0, 100.0), (11.0, 0.0, 0.0))
    c_n, c_t = box_tets((3, 3, 1), (10.0, 10.0, 3.0), (11.0, 0.0, -4.0))
    bottom = np.flatnonzero(np.isclose(m1_n[:, 2], -5.0))
    return FEModel(
        "columns",
        [
            Part("tibia", "bone", a_n, a_t),
            Part("calcaneus", "bone", b_n, b_t),
            Part(
                "m1",
                "muscle",
                m1_n,
                m1_t,
                {
                    "attachment:tibia": np.flatnonzero(np.isclose(m1_n[:, 2], 100.0)),
                    "attachment:calcaneus": bottom[:bottom_nodes],
                    "tendon": np.flatnonzero(m1_n[:, 2] <= 5.0 + 1e-9),
                },
            ),
            Part(
                "m2", "muscle", m2_n, m2_t, {"attachment:tibia": np.flatnonzero(np.isclose(m2_n[:, 2], 100.0))[:top2]}
            ),
            Part("cart", "cartilage", c_n, c_t),
        ],
    )


def configured(**params):
    model = columns()
    record, warnings = configure(model, validated(params))
    return model, record, warnings


def test_fibres_and_interfaces_computed_apart_set_up_the_same_model():
    """The batch computes configure's two halves in two workers, each on its own copy of the model
    (the tendon attachment grown in each), and sets the model up with them."""
    params = validated({})
    whole, apart = columns(bottom_nodes=3), columns(bottom_nodes=3)
    record, warnings = configure(whole, params)
    fibres = model_fibres(pickle.loads(pickle.dumps(apart)), params)
    interfaces = model_interfaces(pickle.loads(pickle.dumps(apart)), params)
    assert configure(apart, params, fibres=fibres, interfaces=interfaces) == (record, warnings)
    grown = record["attachments"]["m1"]["calcaneus"]
    assert grown["nodes"] > grown["nodes_in_hull"] == 3  # the tendon's end grown over, in each half too
    for a, b in zip(whole.parts, apart.parts):
        assert a.node_sets.keys() == b.node_sets.keys() and all(
            np.array_equal(a.node_sets[k], b.node_sets[k]) for k in a.node_sets
        )
        assert (a.fibres is None) == (b.fibres is None) and (a.fibres is None or np.array_equal(a.fibres, b.fibres))
    assert [f.as_dict() for f in whole.interfaces] == [f.as_dict() for f in apart.interfaces]
    assert set(record["fibres"]) == {"m1", "m2"} and len(record["interfaces"]) == 4


def test_every_facing_neighbour_gets_an_interface_of_its_kind():
    model, record, _ = configured()
    found = {f.name: f for f in model.interfaces}
    assert set(found) == {"m1__m2", "cart__calcaneus_tied", "cart__m1", "cart__m2"}
    assert found["m1__m2"].kind == "sliding" and found["cart__calcaneus_tied"].kind == "tied"
    assert found["cart__calcaneus_tied"].primary.part == "cart"  # the soft side against a bone
    # the facing sides: 10 x 100 mm between the columns, 10 x 10 mm under the cartilage
    assert found["m1__m2"].secondary.area_mm2 == pytest.approx(1000.0, rel=1e-9)
    # less m1's tendon from 0 to 5 mm, bound to the calcaneus (its whole end)
    assert found["m1__m2"].primary.area_mm2 == pytest.approx(950.0, rel=0.05)
    assert found["cart__calcaneus_tied"].primary.area_mm2 == pytest.approx(100.0, rel=1e-9)
    assert all(f.gap_mm == pytest.approx(1.0) for f in found.values())
    assert [r["name"] for r in record["interfaces"]] == [f.name for f in model.interfaces]
    assert record["interfaces"][0]["primary_area_mm2"] > 0
    # the bound ends (attachment nodes) are no interface: the tibia touches both tops at 0 mm
    assert not any("tibia" in name for name in found)
    # a tied cartilage is held (no attachment of its own), so it is solved
    assert model.constraint_problems() == {}
    none = columns()
    none.interfaces = find_interfaces(none.parts, validated({"interface_cartilage_bone": "none"}))
    assert "cart" in none.constraint_problems()
    assert find_interfaces(none.parts, validated({"interface_distance": 0.5})) == []


def test_fibres_run_from_origin_to_insertion_and_lines_follow_them():
    model, record, _ = configured()
    m1 = record["fibres"]["m1"]
    assert m1["origin"] == ["attachment:tibia"] and sorted(m1["insertion"]) == ["attachment:calcaneus", "tendon"]
    assert m1["mean_angle_deg"] < 1.0 and m1["towards_insertion"] == 1.0
    assert record["fibres"]["m2"]["insertion"] == ["inferred"]  # only its top is attached
    part = model.get("m1")
    assert np.allclose(np.linalg.norm(part.fibres, axis=1), 1.0)
    assert (part.fibres[:, 2] < -0.99).all()  # from the top (origin) down to the insertion
    lines = fibre_lines(part.nodes, part.tets, part.fibres, count=50)
    assert 40 <= len(lines) <= 50
    for line in lines:
        steps = np.diff(line, axis=0)
        assert (np.abs(steps[:, 2]) > 0.99 * np.linalg.norm(steps, axis=1)).all()
    assert max(np.ptp(line[:, 2]) for line in lines) > 90.0  # some run (almost) the whole column


def test_an_attachment_over_both_extremes_still_leaves_an_inferred_end():
    """The popliteus: one attachment (to the tibia) that holds its lower 60 % and its top layer
    too; the other end is inferred from the nodes it does not hold, at their far extreme (before:
    the top layer, all held, and no fibres)."""
    nodes, tets = box_tets((2, 2, 10), (10.0, 10.0, 100.0))
    z = nodes[:, 2]
    attached = np.flatnonzero((z <= 60.0) | (z >= 100.0))  # mean height 39 mm: the lower end
    sets, up = {"attachment:tibia": attached}, np.array([0.0, 0.0, 1.0])
    origin, insertion, o_keys, i_keys = muscle_ends(nodes, tets, sets, up)
    assert i_keys == ["attachment:tibia"] and o_keys == ["inferred"]
    assert np.array_equal(insertion, attached)
    assert len(origin) == 9 and (z[origin] == 90.0).all()  # the highest layer not held
    fibres, _, result = muscle_fibres(nodes, tets, sets, up)
    assert np.allclose(np.linalg.norm(fibres, axis=1), 1.0) and result.origin == ["inferred"]


def test_a_generated_tendon_binds_its_whole_end_cap_and_weak_attachments_warn():
    model = columns(bottom_nodes=3, top2=3)
    record, warnings = configure(model, validated({}))
    cap = record["attachments"]["m1"]["calcaneus"]
    # the 3 hull nodes grow to every tendon node within 10 mm of the bottom: its 3 layers of 4 x 4
    assert cap == {"nodes": 48, "nodes_in_hull": 3}
    assert np.array_equal(model.get("m1").node_sets["attachment:calcaneus"], model.get("m1").node_sets["tendon"])
    for length, nodes in ((4.0, 16), (0.0, 3)):  # the bottom layer only; the hull's nodes only
        shorter = columns(bottom_nodes=3)
        assert configure(shorter, validated({"tendon_bind_length": length}))[0]["attachments"]["m1"]["calcaneus"] == {
            "nodes": nodes,
            "nodes_in_hull": 3,
        }
    # a tendon bound at its top is not a generated tendon's end: not grown
    top = columns()
    m1 = top.get("m1")
    m1.node_sets["attachment:calcaneus"] = np.flatnonzero(np.isclose(m1.nodes[:, 2], 5.0))[:3]
    assert configure(top, validated({}))[0]["attachments"]["m1"]["calcaneus"]["nodes"] == 3
    assert record["attachments"]["m2"]["tibia"]["nodes"] == 3
    assert [w for w in warnings if "attachment" in w] == [
        "m2: its attachment to tibia binds only 3 tet nodes (fewer than attachment_min_nodes = 10): a weak hold"
    ]


def _ccx_forces(dat):
    """Total reaction forces of the printed set, per printed time: {time: (fx, fy, fz)}."""
    out, lines = {}, Path(dat).read_text().splitlines()
    for i, line in enumerate(lines):
        m = re.search(r"total force .* time\s+(\S+)", line)
        if m:
            row = next(r for r in lines[i + 1 :] if r.strip())
            out[float(m.group(1))] = np.array([float(x) for x in row.split()])
    return out


@pytest.fixture(scope="module")
def ccx_runs(tmp_path_factory):
    out = {}
    for tag, params, flavour in (
        ("fibres", {}, "calculix"),
        ("abaqus", {}, "abaqus"),
        ("isotropic", {"muscle_material": "neo-Hookean"}, "calculix"),
    ):
        work = tmp_path_factory.mktemp(tag)
        model = columns()
        configure(model, validated(params))
        result = write_inp(work / "job.inp", model, flavour=flavour)
        proc = run_ccx(work, "job")
        assert proc.returncode == 0 and "*ERROR" not in proc.stdout, proc.stdout[-2000:]
        out[tag] = (model, result, _ccx_forces(work / "job.dat"), read_frd_displacements(work / "job.frd"), proc.stdout)
    return out


@pytest.mark.parametrize("tag", ["fibres", "abaqus"])
def test_calculix_solves_both_steps_with_interfaces_and_fibres(ccx_runs, tag):
    model, result, forces, disp, log = ccx_runs[tag]
    assert "no tied MPC" not in log  # every tied node found a bone face
    assert any("2 contact pairs" in n or "3 contact pairs" in n for n in result.notes)
    times = sorted(forces)
    assert times[-1] == pytest.approx(2.0) and 1.0 in forces
    # step 2: the calcaneus 2 mm down stretches the first column's muscle along its fibres
    pull = forces[1.0][2] - forces[2.0][2]
    e_fibre = MATERIALS["muscle"].E + model.fibre_modulus
    assert pull == pytest.approx(e_fibre * AREA * STEP_MM / MUSCLE_LENGTH, rel=0.15)
    # step 1 (gravity): the calcaneus carries part of the first column's weight
    weight = MATERIALS["muscle"].density * 9810.0 * AREA * 105.0
    assert 0.2 * weight < forces[1.0][2] < 0.8 * weight
    # the cartilage is tied to the moving calcaneus: it follows it
    first_cart = 1 + sum(len(p.nodes) for p in model.parts[:4])
    cart = np.array([disp[k] for k in range(first_cart, first_cart + len(model.get("cart").nodes))])
    assert cart[:, 2] == pytest.approx(-STEP_MM, abs=0.05)


def test_fibres_make_the_calculix_column_stiffer_along_them(ccx_runs):
    pull = {tag: ccx_runs[tag][2][1.0][2] - ccx_runs[tag][2][2.0][2] for tag in ("fibres", "isotropic")}
    e = MATERIALS["muscle"].E
    assert pull["isotropic"] == pytest.approx(e * AREA * STEP_MM / MUSCLE_LENGTH, rel=0.15)
    assert pull["fibres"] / pull["isotropic"] == pytest.approx((e + 0.2) / e, rel=0.1)


def _febio_rigid(path):
    """{time: {rigid id: (Fx, Fy, Fz, x, y, z)}} from a rigid_body_data log file."""
    out, time = {}, None
    for line in Path(path).read_text().splitlines():
        if line.startswith("*Time"):
            time = float(line.split("=")[1])
            out[time] = {}
        elif line and not line.startswith("*"):
            values = line.split()
            out[time][int(values[0])] = np.array([float(x) for x in values[1:]])
    return out


@pytest.mark.skipif(not FEBIO.exists(), reason="FEBio is not in ../shared/tools/febio")
def test_febio_solves_both_steps_with_interfaces_and_fibres(tmp_path, ccx_runs):
    model, record, _ = configured()
    result = write_feb(tmp_path / "job.feb", model)
    assert any("tied-facet-on-facet" in n for n in result.notes)
    text = (tmp_path / "job.feb").read_text()
    assert text.count('type="sliding-elastic"') == 3 and text.count('type="tied-facet-on-facet"') == 1
    assert 'ElementData type="mat_axis" elem_set="m1"' in text
    proc = subprocess.run(
        [str(FEBIO), "-i", "job.feb", "-silent"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    log = (tmp_path / "job.log").read_text(errors="replace")
    assert "N O R M A L   T E R M I N A T I O N" in log, (proc.stdout + log)[-3000:]
    ids = {m.group(2): int(m.group(1)) for m in re.finditer(r'<material id="(\d+)" name="([^"]+)"', text)}
    rigid = _febio_rigid(tmp_path / "job_rigid.txt")
    calcaneus = ids["calcaneus_rigid"]
    start, end = rigid[min(rigid)][calcaneus], rigid[max(rigid)][calcaneus]
    assert max(rigid) == pytest.approx(2.0)
    assert end[5] - start[5] == pytest.approx(-STEP_MM, abs=1e-6)  # the bone moved down 2 mm
    after_gravity = min((t for t in rigid if t >= 1.0 - 1e-9), key=lambda t: abs(t - 1.0))
    pull = rigid[after_gravity][calcaneus][2] - end[2]
    ccx_pull = ccx_runs["fibres"][2][1.0][2] - ccx_runs["fibres"][2][2.0][2]
    assert pull == pytest.approx(ccx_pull, rel=0.2)  # the same stretch in both solvers


def test_a_ligament_tied_to_a_bone_only_at_its_lower_end_is_named():
    # the knee's lateral collateral ligament, its femur not in the data: tied to the fibula only
    bone_n, bone_t = box_tets((3, 3, 1), (30.0, 30.0, 10.0), (0.0, 0.0, -10.0))
    lig_n, lig_t = box_tets((2, 2, 10), (6.0, 6.0, 50.0), (12.0, 12.0, 0.5))
    plate_n, plate_t = box_tets((3, 6, 1), (9.0, 28.0, 3.0), (1.0, 1.0, 0.5))  # on the bone, beside it

    def model():
        return FEModel(
            "knee",
            [
                Part("fibula", "bone", bone_n, bone_t),
                Part("lcl", "ligament", lig_n, lig_t),
                Part("plate", "cartilage", plate_n, plate_t),
            ],
        )

    held = model()
    _, warnings = configure(held, validated({}))
    assert {f.name for f in held.interfaces} >= {"lcl__fibula_tied", "plate__fibula_tied"}
    lower = [w for w in warnings if "lower end" in w]
    # both are tied over their lowest faces only; the cartilage's tie is wider than it is tall
    assert len(lower) == 1 and lower[0].startswith("lcl: held only at its lower end (every bound node in the lowest 0%")
    _, warnings = configure(model(), validated({"interface_ligament_bone": "none"}))
    assert not [w for w in warnings if w.startswith("lcl:") and "lower end" in w]


def test_vtu_carries_the_fibres_for_meshio(tmp_path):
    meshio = pytest.importorskip("meshio", reason="meshio not installed (pip install meshio==5.3.5)")
    model, _, _ = configured()
    write_vtu(tmp_path / "m.vtu", model)
    mesh = meshio.read(tmp_path / "m.vtu")
    fibre = mesh.cell_data["fibre"][0]
    object_id = mesh.cell_data["object_id"][0]
    assert fibre.shape == (len(mesh.cells[0].data), 3)
    m1 = [p.name for p in model.parts].index("m1")
    assert np.allclose(np.linalg.norm(fibre[object_id == m1], axis=1), 1.0)
    assert (fibre[object_id == m1][:, 2] < -0.99).all()
    bones = np.isin(object_id, [0, 1])
    assert (fibre[bones] == 0).all()


def test_a_part_held_only_at_its_lower_end_is_named():
    model = columns()
    m2 = model.get("m2")
    m2.node_sets = {"attachment:calcaneus": np.flatnonzero(np.isclose(m2.nodes[:, 2], 0.0))}
    _, warnings = configure(model, validated({}))
    assert [w for w in warnings if "lower end" in w] == [
        "m2: held only at its lower end (every bound node in the lowest 0% of its height): under gravity it "
        'tips over; add the bone it comes from, or tie it to its neighbours (interface_soft_soft = "tied")'
    ]
    # hanging from its top (the columns as built), or tied to its neighbours: held
    assert not [w for w in configure(columns(), validated({}))[1] if "lower end" in w]
    tied = columns()
    tied.get("m2").node_sets = dict(m2.node_sets)
    assert not [w for w in configure(tied, validated({"interface_soft_soft": "tied"}))[1] if "lower end" in w]
