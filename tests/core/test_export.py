"""FE model, FEBio / CalculiX / VTU exporters: files read back by readers written here, and a
real CalculiX solve checked against the analytic sag of a column hanging under its own weight."""

import base64
import json
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from core.errors import SinewError
from tests.ccx import read_frd_displacements
from core.export_calculix import write_inp
from core.export_febio import write_feb
from core.export_vtu import write_vtu
from core.fe_model import GRAVITY_MM_S2, MATERIALS, FEModel, Part, elements_within
from core.tetmesh import tet_element_quality as tet_quality
from core.tetmesh import tet_volumes as tet_signed_volumes

# ---------------------------------------------------------------- constructed meshes


def box_tets(shape, size, origin=(0.0, 0.0, 0.0)):
    """Conforming tet mesh of a box: each grid cube split into the 6 Kuhn tets of its diagonal."""
    nx, ny, nz = shape
    axes = [np.linspace(0.0, s, n + 1) for s, n in zip(size, shape)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + np.asarray(origin, float)
    idx = np.arange(len(nodes)).reshape(nx + 1, ny + 1, nz + 1)
    cube = np.stack(
        [
            idx[:-1, :-1, :-1],
            idx[1:, :-1, :-1],
            idx[1:, 1:, :-1],
            idx[:-1, 1:, :-1],
            idx[:-1, :-1, 1:],
            idx[1:, :-1, 1:],
            idx[1:, 1:, 1:],
            idx[:-1, 1:, 1:],
        ],
        -1,
    ).reshape(-1, 8)
    kuhn = [(0, 1, 2, 6), (0, 2, 3, 6), (0, 3, 7, 6), (0, 7, 4, 6), (0, 4, 5, 6), (0, 5, 1, 6)]
    tets = np.concatenate([cube[:, k] for k in kuhn])
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    negative = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) < 0
    tets[negative] = tets[negative][:, [0, 2, 1, 3]]
    return nodes, tets


LENGTH = 100.0
TENDON_LENGTH = 10.0


def hanging_model():
    """A bone block above a 10x10x100 mm muscle column whose top face is attached to it and whose
    lowest 10 mm are tendon; a third, floating muscle has no attachment."""
    bone_n, bone_t = box_tets((2, 2, 2), (20.0, 20.0, 10.0), (0.0, 0.0, LENGTH))
    mus_n, mus_t = box_tets((3, 3, 20), (10.0, 10.0, LENGTH), (5.0, 5.0, 0.0))
    top = np.flatnonzero(np.isclose(mus_n[:, 2], LENGTH))
    tendon = np.flatnonzero(mus_n[:, 2] <= TENDON_LENGTH + 1e-9)
    float_n, float_t = box_tets((2, 2, 2), (10.0, 10.0, 10.0), (60.0, 0.0, 0.0))
    return FEModel(
        "hanging",
        [
            Part("tibia_l", "bone", bone_n, bone_t),
            Part("soleus_l", "muscle", mus_n, mus_t, {"attachment:tibia_l": top, "tendon": tendon}),
            Part("floating_l", "muscle", float_n, float_t),
        ],
    )


# ---------------------------------------------------------------- independent readers


def read_inp(path):
    """Keyword blocks of an .inp: list of (keyword line, [data lines])."""
    blocks = []
    for line in open(path).read().splitlines():
        if line.startswith("**") or not line.strip():
            continue
        if line.startswith("*"):
            blocks.append((line, []))
        else:
            blocks[-1][1].append(line)
    return blocks


def _opt(keyword_line, key):
    m = re.search(rf"{key}\s*=\s*([^,\s]+)", keyword_line, re.I)
    return m.group(1).upper() if m else None


def inp_model(path):
    """Nodes {id: xyz}, elements {id: nodes}, element sets and node sets (resolved) of an .inp."""
    nodes, elements, elsets, nsets, blocks = {}, {}, {}, {}, read_inp(path)
    for kw, data in blocks:
        head = kw.split(",")[0].strip().upper()
        rows = [[t.strip() for t in d.split(",") if t.strip()] for d in data]
        if head == "*NODE":
            for r in rows:
                nodes[int(r[0])] = np.array([float(x) for x in r[1:4]])
            if _opt(kw, "NSET"):
                nsets[_opt(kw, "NSET")] = {int(r[0]) for r in rows}
        elif head == "*ELEMENT":
            assert _opt(kw, "TYPE") == "C3D4"
            ids = set()
            for r in rows:
                elements[int(r[0])] = [int(x) for x in r[1:5]]
                ids.add(int(r[0]))
            elsets.setdefault(_opt(kw, "ELSET"), set()).update(ids)
        elif head in ("*ELSET", "*NSET"):
            target, name = (elsets, _opt(kw, "ELSET")) if head == "*ELSET" else (nsets, _opt(kw, "NSET"))
            members = set()
            tokens = [t for r in rows for t in r]
            if "GENERATE" in kw.upper():
                a, b, step = (int(t) for t in tokens)
                members = set(range(a, b + 1, step))
            else:
                for t in tokens:
                    members |= target[t.upper()] if not t.lstrip("-").isdigit() else {int(t)}
            target.setdefault(name, set()).update(members)
    return nodes, elements, elsets, nsets, blocks


def read_vtu(path):
    """Decode a VTK XML UnstructuredGrid with inline binary (UInt64 header) or ascii arrays."""
    root = ET.parse(path).getroot()
    assert root.get("type") == "UnstructuredGrid" and root.get("byte_order") == "LittleEndian"
    assert root.get("header_type") == "UInt64"
    dtypes = {"Float64": "<f8", "Int64": "<i8", "Int32": "<i4", "UInt8": "u1"}

    def decode(el):
        raw = base64.b64decode(el.text.strip())
        nbytes = int(np.frombuffer(raw[:8], "<u8")[0])
        assert nbytes == len(raw) - 8, "header byte count does not match the data"
        values = np.frombuffer(raw[8:], dtypes[el.get("type")])
        ncomp = int(el.get("NumberOfComponents", "1"))
        return values.reshape(-1, ncomp) if ncomp > 1 else values

    grid = root.find("UnstructuredGrid")
    piece = grid.find("Piece")
    out = {"n_points": int(piece.get("NumberOfPoints")), "n_cells": int(piece.get("NumberOfCells"))}
    for section in ("PointData", "CellData", "Points", "Cells"):
        out[section] = {a.get("Name"): decode(a) for a in piece.find(section)}
    out["FieldData"] = {a.get("Name"): decode(a) for a in grid.find("FieldData")}
    return out


def id_names(field_data, prefix):
    """Names by id from FieldData arrays ``<prefix>:<name>`` = [id] (the .vtu's name tables)."""
    table = {
        int(np.asarray(v).ravel()[0]): k.split(":", 1)[1] for k, v in field_data.items() if k.startswith(prefix + ":")
    }
    assert sorted(table) == list(range(len(table))), "ids are not 0..n-1"
    return [table[i] for i in range(len(table))]


def run_ccx(workdir, job):
    if shutil.which("ccx") is None:
        pytest.fail("CalculiX 'ccx' is not on PATH (apt-get install -y calculix-ccx)")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(["ccx", "-i", job], cwd=workdir, capture_output=True, text=True, timeout=300, env=env)


# ---------------------------------------------------------------- model


def test_tendon_elements_are_the_tets_inside_the_tendon_set():
    nodes, tets = box_tets((2, 2, 4), (10.0, 10.0, 40.0))
    tendon = np.flatnonzero(nodes[:, 2] <= 10.0)
    part = Part("m", "muscle", nodes, tets, {"tendon": tendon})
    brute = [k for k, t in enumerate(tets) if all(n in set(tendon) for n in t)]
    assert part.tendon_elements.tolist() == brute
    assert np.array_equal(elements_within(tets, tendon, len(nodes)), brute)
    assert 0 < len(brute) < len(tets)


def test_tet_quality_of_a_regular_tet_and_both_orientations():
    regular = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    for tet in ([0, 1, 2, 3], [1, 0, 2, 3]):
        dihedral, ratio = tet_quality(regular, np.array([tet]))
        assert dihedral[0] == pytest.approx(np.degrees(np.arccos(1 / 3)))
        assert ratio[0] == pytest.approx(np.sqrt(6) / 4)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    assert tet_signed_volumes(flat, np.array([[0, 1, 2, 3]]))[0] == 0


def test_validate_rejects_what_a_solver_would_reject():
    nodes, tets = box_tets((1, 1, 2), (10.0, 10.0, 20.0))
    bone = Part("tibia_l", "bone", *box_tets((1, 1, 1), (10.0, 10.0, 10.0), (0, 0, 30)))
    flipped = tets.copy()
    flipped[3] = flipped[3][[1, 0, 2, 3]]
    with pytest.raises(SinewError, match="1 of 12 tets are inverted"):
        FEModel("m", [bone, Part("soleus_l", "muscle", nodes, flipped)]).validate()
    with pytest.raises(SinewError, match="out of range"):
        Part("soleus_l", "muscle", nodes, tets, {"tendon": [0, len(nodes)]})
    with pytest.raises(SinewError, match="not a bone part"):
        FEModel("m", [bone, Part("soleus_l", "muscle", nodes, tets, {"attachment:femur_l": [0, 1, 2]})]).validate()
    with pytest.raises(SinewError, match="unknown role"):
        Part("x", "skin", nodes, tets)
    with pytest.raises(SinewError, match="duplicate"):
        FEModel("m", [bone, bone]).validate()
    with pytest.raises(SinewError, match="collide"):
        FEModel("m", [Part("a-b", "bone", nodes, tets), Part("a_b", "bone", nodes, tets)]).validate()
    with pytest.raises(SinewError, match=r"\(k, 4\)"):
        Part("x", "muscle", nodes, tets[:, :3])


def test_without_missing_bones_drops_and_names_the_dangling_attachments():
    nodes, tets = box_tets((1, 1, 2), (10.0, 10.0, 20.0))
    bone = Part("tibia_l", "bone", *box_tets((1, 1, 1), (10.0, 10.0, 10.0), (0, 0, 30)))
    sets = {"attachment:femur_l": [0, 1, 2], "attachment:tibia_l": np.flatnonzero(nodes[:, 2] > 19)}
    model, dropped = FEModel("m", [bone, Part("soleus_l", "muscle", nodes, tets, sets)]).without_missing_bones()
    assert dropped == [("soleus_l", "femur_l")]
    model.validate()
    assert list(model.get("soleus_l").attachments) == ["tibia_l"]


def test_unconstrained_parts_are_found_and_reasons_given():
    bone = Part("tibia_l", "bone", *box_tets((1, 1, 1), (10.0, 10.0, 10.0), (0, 0, 30)))
    n, t = box_tets((2, 2, 2), (10.0, 10.0, 20.0))
    top = np.flatnonzero(np.isclose(n[:, 2], 20.0))
    edge = np.flatnonzero(np.isclose(n[:, 2], 20.0) & np.isclose(n[:, 1], 0.0))  # one straight line
    # a second, disconnected piece of the same part, with no attached node
    n2 = np.vstack([n, n + [30.0, 0, 0]])
    t2 = np.vstack([t, t + len(n)])
    model = FEModel(
        "m",
        [
            bone,
            Part("held", "muscle", n, t, {"attachment:tibia_l": top}),
            Part("no_attachment", "muscle", n, t),
            Part("collinear", "muscle", n, t, {"attachment:tibia_l": edge}),
            Part("two_pieces", "muscle", n2, t2, {"attachment:tibia_l": top}),
        ],
    )
    problems = model.constraint_problems()
    assert set(problems) == {"no_attachment", "collinear", "two_pieces"}
    assert "no attachment" in problems["no_attachment"]
    assert "1 of 2 connected pieces" in problems["two_pieces"]
    assert model.unconstrained_parts() == list(problems)


def test_gravity_follows_the_superior_axis():
    model = FEModel.with_superior("m", [], [0.0, -2.0, 0.0])
    assert np.allclose(model.gravity, [0.0, GRAVITY_MM_S2, 0.0])


# ---------------------------------------------------------------- CalculiX


@pytest.mark.parametrize("solver", ["ITERATIVE CHOLESKY", "SPOOLES"])
def test_calculix_solves_the_hanging_column(tmp_path, solver):
    model = hanging_model()
    result = write_inp(tmp_path / "job.inp", model, solver=solver)
    assert list(result.left_out) == ["floating_l"]
    proc = run_ccx(tmp_path, "job")
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-2000:]
    assert "*ERROR" not in log
    assert (tmp_path / "job.frd").stat().st_size > 0 and (tmp_path / "job.dat").exists()

    nodes, _, _, nsets, _ = inp_model(tmp_path / "job.inp")
    disp = read_frd_displacements(tmp_path / "job.frd")
    assert sorted(disp) == sorted(nodes)
    u = np.array([disp[k] for k in sorted(nodes)])
    assert np.isfinite(u).all()
    fixed = sorted(nsets["FIXED"])
    assert np.abs(np.array([disp[k] for k in fixed])).max() == 0.0
    # sag of a column hanging under its own weight: rho g L^2 / (2 E), the stiff tendon at
    # the bottom carrying its share without stretching
    m = MATERIALS["muscle"]
    expected = m.density * GRAVITY_MM_S2 * (LENGTH**2 - TENDON_LENGTH**2) / (2 * m.E)
    assert -u[:, 2].min() == pytest.approx(expected, rel=0.15)
    assert u[:, 2].max() <= 1e-9  # everything moves down, along gravity


def test_calculix_rejects_the_opposite_orientation(tmp_path):
    """Pins the convention write_inp relies on: ccx refuses tets with the two nodes swapped."""
    write_inp(tmp_path / "good.inp", hanging_model())
    out, in_elements = [], False
    for line in (tmp_path / "good.inp").read_text().splitlines():
        if line.startswith("*"):
            in_elements = line.upper().startswith("*ELEMENT")
        elif in_elements:
            e, a, b, c, d = line.split(",")
            line = ",".join([e, b, a, c, d])
        out.append(line)
    (tmp_path / "flipped.inp").write_text("\n".join(out) + "\n")
    proc = run_ccx(tmp_path, "flipped")
    assert proc.returncode != 0 or "*ERROR" in proc.stdout
    assert "jacobian" in (proc.stdout + proc.stderr).lower()


def test_inp_is_consistent(tmp_path):
    model = hanging_model()
    result = write_inp(tmp_path / "m.inp", model)
    text = (tmp_path / "m.inp").read_text()
    assert max(len(line) for line in text.splitlines()) <= 132
    assert "FLOATING_L" not in text.split("*HEADING")[1]
    nodes, elements, elsets, nsets, blocks = inp_model(tmp_path / "m.inp")
    assert sorted(nodes) == list(range(1, len(nodes) + 1))
    assert sorted(elements) == list(range(1, len(elements) + 1))
    assert (result.nodes, result.elements) == (len(nodes), len(elements))
    conn = np.array([elements[k] for k in sorted(elements)])
    xyz = np.array([nodes[k] for k in sorted(nodes)])
    assert conn.min() >= 1 and conn.max() <= len(nodes)
    assert (tet_signed_volumes(xyz, conn - 1) > 0).all()

    # every element has exactly one section; every referenced set and material exists
    materials = {_opt(kw, "NAME") for kw, _ in blocks if kw.upper().startswith("*MATERIAL")}
    sectioned = []
    for kw, data in blocks:
        head = kw.split(",")[0].upper()
        if head == "*SOLID SECTION":
            assert _opt(kw, "MATERIAL") in materials
            sectioned += sorted(elsets[_opt(kw, "ELSET")])
        elif head == "*BOUNDARY":
            assert all(d.split(",")[0].strip().upper() in nsets for d in data)
        elif head == "*DLOAD":
            name, kind, g, *direction = [t.strip() for t in data[0].split(",")]
            assert name.upper() in elsets and kind.upper() == "GRAV"
            assert float(g) == pytest.approx(GRAVITY_MM_S2)
            assert np.allclose([float(x) for x in direction], [0, 0, -1])
    assert sorted(sectioned) == sorted(elements)
    # tendon elements get the tendon material, which is stiffer than muscle
    assert len(elsets["SOLEUS_L_TENDON"]) == result.parts["soleus_l"]["tendon_elements"] > 0
    elastic = {}
    for k, (kw, _) in enumerate(blocks):
        if kw.upper().startswith("*MATERIAL"):
            elastic[_opt(kw, "NAME")] = float(blocks[k + 1][1][0].split(",")[0])
    assert elastic["TENDON"] > elastic["MUSCLE"]
    # bones and attachments fixed, nothing else
    bone_nodes = nsets["TIBIA_L_N"]
    assert nsets["FIXED"] == bone_nodes | nsets["SOLEUS_L_ATTACH_TIBIA_L"]
    assert len(nsets["SOLEUS_L_ATTACH_TIBIA_L"]) == result.parts["soleus_l"]["node_sets"]["attachment:tibia_l"]
    with pytest.raises(SinewError, match="unknown CalculiX solver"):
        write_inp(tmp_path / "other.inp", model, solver="GAUSS")


def test_a_failed_export_leaves_the_previous_file(tmp_path):
    path = tmp_path / "m.inp"
    write_inp(path, hanging_model())
    before = path.read_text()
    bad = hanging_model()
    bad.parts[1].tets[0] = bad.parts[1].tets[0][[1, 0, 2, 3]]
    with pytest.raises(SinewError, match="inverted"):
        write_inp(path, bad)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.inp"]


# ---------------------------------------------------------------- FEBio


def _ids(text):
    return [int(t) for t in text.replace("\n", ",").split(",") if t.strip()]


def test_feb_is_well_formed_and_every_reference_resolves(tmp_path):
    model = hanging_model()
    bone2 = Part("calcaneus_l", "bone", *box_tets((1, 1, 1), (20.0, 20.0, 5.0), (0.0, 0.0, -10.0)))
    soleus = model.get("soleus_l")
    bottom = np.flatnonzero(np.isclose(soleus.nodes[:, 2], 0.0))
    low_corner = np.flatnonzero(
        (soleus.nodes[:, 2] <= 0.0) | (np.isclose(soleus.nodes[:, 2], 5.0) & np.isclose(soleus.nodes[:, 0], 5.0))
    )
    soleus.node_sets["attachment:calcaneus_l"] = bottom
    soleus.node_sets["attachment:tibia_l"] = np.union1d(soleus.node_sets["attachment:tibia_l"], low_corner[:3])
    model = FEModel(
        model.name,
        [
            model.parts[0],
            bone2,
            Part(soleus.name, soleus.role, soleus.nodes, soleus.tets, soleus.node_sets),
            model.parts[2],
        ],
    )
    result = write_feb(tmp_path / "m.feb", model)
    root = ET.parse(tmp_path / "m.feb").getroot()
    assert root.tag == "febio_spec" and root.get("version") == "4.0"
    assert root.find("Module").get("type") == "solid"
    assert root.find("Control/analysis").text == "STATIC"

    mats = root.findall("Material/material")
    assert [int(m.get("id")) for m in mats] == list(range(1, len(mats) + 1))
    mat = {m.get("name"): m for m in mats}
    rigid = {n for n, m in mat.items() if m.get("type") == "rigid body"}
    assert rigid == {"tibia_l_rigid", "calcaneus_l_rigid"}
    assert mat["muscle"].get("type") == mat["tendon"].get("type") == "neo-Hookean"
    assert float(mat["tendon"].find("E").text) > float(mat["muscle"].find("E").text)

    mesh = root.find("Mesh")
    node_ids, xyz = [], []
    for section in mesh.findall("Nodes"):
        for n in section.findall("node"):
            node_ids.append(int(n.get("id")))
            xyz.append([float(x) for x in n.text.split(",")])
    assert node_ids == list(range(1, len(node_ids) + 1))
    xyz = np.array(xyz)
    parts, elem_ids, conn = {}, [], []
    for section in mesh.findall("Elements"):
        assert section.get("type") == "tet4"
        ids = [int(e.get("id")) for e in section.findall("elem")]
        rows = [[int(x) for x in e.text.split(",")] for e in section.findall("elem")]
        parts[section.get("name")] = ids
        elem_ids += ids
        conn += rows
    assert elem_ids == list(range(1, len(elem_ids) + 1))
    conn = np.array(conn)
    assert conn.min() >= 1 and conn.max() <= len(node_ids)
    assert (tet_signed_volumes(xyz, conn - 1) > 0).all()
    assert (result.nodes, result.elements) == (len(node_ids), len(elem_ids))
    assert "floating_l" not in parts and "floating_l" in result.left_out
    assert len(parts["soleus_l_tendon"]) == result.parts["soleus_l"]["tendon_elements"] > 0

    domains = {d.get("name"): d.get("mat") for d in root.findall("MeshDomains/SolidDomain")}
    assert set(domains) == set(parts)
    assert all(m in mat for m in domains.values())
    assert domains["soleus_l"] == "muscle" and domains["soleus_l_tendon"] == "tendon"
    assert domains["tibia_l"] == "tibia_l_rigid"

    node_sets = {s.get("name"): _ids(s.text) for s in mesh.findall("NodeSet")}
    assert all(1 <= i <= len(node_ids) for ids in node_sets.values() for i in ids)
    assert (
        len(node_sets["soleus_l_attach_calcaneus_l"]) == result.parts["soleus_l"]["node_sets"]["attachment:calcaneus_l"]
    )
    bound = []
    for bc in root.findall("Boundary/bc"):
        assert bc.get("type") == "rigid" and bc.get("node_set") in node_sets
        assert bc.find("rb").text in rigid
        bound += node_sets[bc.get("node_set")]
    assert len(bound) == len(set(bound)), "a node bound to two rigid bodies"
    assert any("first bone only" in n for n in result.notes)
    fixed = {bc.find("rb").text for bc in root.findall("Rigid/rigid_bc") if bc.get("type") == "rigid_fixed"}
    assert fixed == rigid
    for bc in root.findall("Rigid/rigid_bc"):
        assert [int(bc.find(f"R{d}_dof").text) for d in "xyzuvw"] == [1] * 6

    lcs = {lc.get("id") for lc in root.findall("LoadData/load_controller")}
    loads = root.findall("Loads/body_load")
    assert {bl.get("elem_set") for bl in loads} == {"soleus_l", "soleus_l_tendon"}
    for bl in loads:
        assert bl.get("type") == "const"
        assert all(bl.find(a).get("lc") in lcs for a in "xyz")
        # FEBio's const body load is minus the body force: gravity -z is written +z
        assert [float(bl.find(a).text) for a in "xyz"] == [0.0, 0.0, GRAVITY_MM_S2]


# ---------------------------------------------------------------- VTU


def test_vtu_reads_back_with_names_roles_and_node_sets(tmp_path):
    model = hanging_model()
    result = write_vtu(tmp_path / "m.vtu", model)
    vtu = read_vtu(tmp_path / "m.vtu")
    assert id_names(vtu["FieldData"], "object_id") == [p.name for p in model.parts]
    roles = id_names(vtu["FieldData"], "role_id")
    points, cells = vtu["Points"]["Points"], vtu["Cells"]
    assert points.shape == (vtu["n_points"], 3) == (result.nodes, 3)
    assert (cells["types"] == 10).all() and len(cells["types"]) == vtu["n_cells"] == result.elements
    assert np.array_equal(cells["offsets"], 4 * np.arange(1, vtu["n_cells"] + 1))
    conn = cells["connectivity"].reshape(-1, 4)
    assert conn.min() == 0 and conn.max() == len(points) - 1
    assert (tet_signed_volumes(points, conn) > 0).all()

    object_id, role_id = vtu["CellData"]["object_id"], vtu["CellData"]["role_id"]
    for i, part in enumerate(model.parts):
        mine = object_id == i
        assert mine.sum() == len(part.tets)
        assert {roles[r] for r in role_id[mine]} == {part.role}
        # the part's cells use exactly the part's points
        used = np.unique(conn[mine])
        assert np.allclose(np.sort(points[used], axis=0), np.sort(part.nodes, axis=0))
        assert vtu["CellData"]["in_solve"][mine].all() == (part.name != "floating_l")
    soleus = model.get("soleus_l")
    assert vtu["CellData"]["tendon"].sum() == len(soleus.tendon_elements) > 0
    for key in ("attachment:tibia_l", "tendon"):
        marked = vtu["PointData"][f"nodeset_{key}"]
        assert marked.sum() == len(soleus.node_sets[key])
        assert np.allclose(np.sort(points[marked == 1], axis=0), np.sort(soleus.nodes[soleus.node_sets[key]], axis=0))


def test_reports_count_what_the_files_hold(tmp_path):
    model = hanging_model()
    summary = model.summary()
    for write, name in ((write_inp, "m.inp"), (write_feb, "m.feb"), (write_vtu, "m.vtu")):
        report = write(tmp_path / name, model).as_dict()
        assert json.loads(json.dumps(report)) == report
        assert report["path"].endswith(name)
        for part, entry in report["parts"].items():
            assert entry["inverted"] == 0
            assert entry["elements"] == summary[part]["elements"]
            assert 0 < entry["min_dihedral_deg"] < 90 and entry["max_radius_edge"] >= np.sqrt(6) / 4
        assert report["nodes"] == sum(e["nodes"] for e in report["parts"].values())
    vtu = read_vtu(tmp_path / "m.vtu")
    assert vtu["n_points"] == sum(e["nodes"] for e in summary.values())
    assert summary["soleus_l"]["volume_mm3"] == pytest.approx(10.0 * 10.0 * LENGTH)


# ---------------------------------------------------------------- phantom, end to end


def test_calculix_solves_the_exported_phantom(tmp_path, phantom):
    """Phantom objects the default mesher meshes (coarse sizing for speed), node sets from the hulls, all three
    files written; ccx must end normally with finite displacements and the bones held still."""
    from core.hulls import node_sets, object_hulls
    from core.tetmesh import Sizing, tetrahedralize

    coarse = Sizing(facet_size=10.0, facet_distance=1.5, cell_radius_edge=2.0, cell_size=8.0)
    parts = []
    for obj in phantom.objects:
        if obj.name == "gastrocnemius":  # the fold makes it a tetwild case, which is slow
            continue
        nodes, tets, _ = tetrahedralize(obj.vertices, obj.faces, sizing=coarse, name=obj.name)
        sets = node_sets(nodes, object_hulls(obj)) if obj.role != "bone" else {}
        parts.append(Part(obj.name, obj.role, nodes, tets, sets))
    model = FEModel.with_superior(phantom.name, parts, phantom.superior)
    assert model.constraint_problems() == {}
    result = write_inp(tmp_path / "phantom.inp", model)
    write_feb(tmp_path / "phantom.feb", model)
    write_vtu(tmp_path / "phantom.vtu", model)
    assert result.parts["tibialis_anterior"]["tendon_elements"] > 0
    proc = run_ccx(tmp_path, "phantom")
    assert proc.returncode == 0 and "*ERROR" not in proc.stdout, (proc.stdout + proc.stderr)[-2000:]
    nodes, _, _, nsets, _ = inp_model(tmp_path / "phantom.inp")
    disp = read_frd_displacements(tmp_path / "phantom.frd")
    assert len(disp) == len(nodes) == result.nodes
    u = np.array(list(disp.values()))
    assert np.isfinite(u).all() and np.abs(u).max() > 0
    assert all(disp[k] == (0.0, 0.0, 0.0) for k in nsets["TIBIA_N"] | nsets["FIBULA_N"])
    soleus = np.array([disp[k] for k in nsets["SOLEUS_N"]])
    assert soleus[:, 2].mean() < 0  # sags along gravity (-z, the phantom's superior is +z)
