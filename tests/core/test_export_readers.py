"""The export files read by tools Sinew did not write: meshio (.vtu, .inp) and VTK (.vtu), and
ccx for both .inp flavours. Skipped with the reason when meshio or vtk is not installed."""

import numpy as np
import pytest

from core.errors import SinewError
from core.export_calculix import write_inp
from core.export_vtu import write_vtu
from core.fe_model import assemble
from tests.ccx import read_frd_displacements
from tests.core.test_export import hanging_model, id_names, inp_model, read_vtu, run_ccx

CELL_ARRAYS = ("object_id", "role_id", "tendon", "in_solve")


def _meshio():
    return pytest.importorskip("meshio", reason="meshio not installed (pip install meshio==5.3.5)")


def _vtk_reader(path):
    pytest.importorskip("vtkmodules", reason="vtk not installed (pip install vtk==9.7.1)")
    from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridReader

    reader = vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(path))
    reader.Update()
    assert reader.GetErrorCode() == 0
    return reader.GetOutput()


def _sorted_rows(points):
    return points[np.lexsort(points.T[::-1])]


@pytest.fixture
def vtu(tmp_path):
    model = hanging_model()
    path = tmp_path / "m.vtu"
    result = write_vtu(path, model)
    return model, result, path, read_vtu(path)


def test_meshio_reads_the_vtu_with_every_array_and_the_names(vtu):
    meshio = _meshio()
    model, result, path, own = vtu
    mesh = meshio.read(path)
    assert [block.type for block in mesh.cells] == ["tetra"]
    assert len(mesh.cells[0].data) == result.elements == sum(len(p.tets) for p in model.parts)
    assert np.array_equal(mesh.cells[0].data, own["Cells"]["connectivity"].reshape(-1, 4))
    assert np.array_equal(mesh.points, own["Points"]["Points"])
    assert sorted(mesh.cell_data) == sorted(CELL_ARRAYS)
    for name in CELL_ARRAYS:
        assert np.array_equal(mesh.cell_data[name][0], own["CellData"][name])
    assert sorted(mesh.point_data) == sorted(own["PointData"]) == ["nodeset_attachment:tibia_l", "nodeset_tendon"]
    soleus = model.get("soleus_l")
    for key in ("attachment:tibia_l", "tendon"):
        marked = mesh.point_data[f"nodeset_{key}"] == 1
        assert marked.sum() == len(soleus.node_sets[key]) > 0
        assert np.allclose(_sorted_rows(mesh.points[marked]), _sorted_rows(soleus.nodes[soleus.node_sets[key]]))
    objects = id_names(mesh.field_data, "object_id")
    assert objects == [p.name for p in model.parts]
    roles = id_names(mesh.field_data, "role_id")
    object_id, role_id = mesh.cell_data["object_id"][0], mesh.cell_data["role_id"][0]
    for i, part in enumerate(model.parts):
        assert (object_id == i).sum() == len(part.tets)
        assert {roles[r] for r in role_id[object_id == i]} == {part.role}


def test_vtk_reads_the_vtu_with_every_array_and_the_names(vtu):
    model, result, path, own = vtu
    grid = _vtk_reader(path)
    from vtkmodules.util.numpy_support import vtk_to_numpy

    assert grid.GetNumberOfCells() == result.elements and grid.GetNumberOfPoints() == result.nodes
    assert {grid.GetCellType(k) for k in range(grid.GetNumberOfCells())} == {10}
    assert np.array_equal(vtk_to_numpy(grid.GetPoints().GetData()), own["Points"]["Points"])
    assert np.array_equal(vtk_to_numpy(grid.GetCells().GetConnectivityArray()), own["Cells"]["connectivity"])

    def arrays(data):
        return {data.GetArrayName(k): vtk_to_numpy(data.GetArray(k)) for k in range(data.GetNumberOfArrays())}

    cell, point, field = arrays(grid.GetCellData()), arrays(grid.GetPointData()), arrays(grid.GetFieldData())
    assert sorted(cell) == sorted(CELL_ARRAYS) and sorted(point) == sorted(own["PointData"])
    for name in CELL_ARRAYS:
        assert np.array_equal(cell[name], own["CellData"][name])
    for name, values in point.items():
        assert np.array_equal(values, own["PointData"][name]) and values.sum() > 0
    assert id_names(field, "object_id") == [p.name for p in model.parts]
    roles = id_names(field, "role_id")
    assert [roles[r] for r in np.unique(cell["role_id"])] == sorted({p.role for p in model.parts}, key=roles.index)


@pytest.mark.parametrize("flavour", ["calculix", "abaqus"])
def test_meshio_reads_the_inp_with_every_set_filled(tmp_path, flavour):
    meshio = _meshio()
    model = hanging_model()
    path = tmp_path / "m.inp"
    result = write_inp(path, model, flavour=flavour)
    mesh = meshio.read(path, file_format="abaqus")
    assert len(mesh.points) == result.nodes
    assert [block.type for block in mesh.cells] == ["tetra"] * len(mesh.cells)
    assert sum(len(block.data) for block in mesh.cells) == result.elements
    nodes, elements, _, nsets, _ = inp_model(path)
    # every node set is non-empty in meshio and holds what the set-resolving reader finds
    assert sorted(mesh.point_sets) == sorted(nsets)
    for name, members in nsets.items():
        got = mesh.point_sets[name]
        assert len(got) == len(members) > 0, name
        assert set((np.asarray(got) + 1).tolist()) == members, name
    # FIXED = the bone's nodes and the soleus attachment, by position (Sinew's own sets)
    parts = [p for p in model.parts if p.name not in result.left_out]
    soleus = model.get("soleus_l")
    expected = np.vstack([model.get("tibia_l").nodes, soleus.nodes[soleus.node_sets["attachment:tibia_l"]]])
    assert np.allclose(_sorted_rows(mesh.points[mesh.point_sets["FIXED"]]), _sorted_rows(expected))
    tendon_n = mesh.point_sets["SOLEUS_L_TENDON_N"]
    assert np.allclose(_sorted_rows(mesh.points[tendon_n]), _sorted_rows(soleus.nodes[soleus.node_sets["tendon"]]))
    # element sets: the per-part set, its tendon part and the gravity set, all filled
    asm = assemble(parts)
    counts = {name: sum(len(ids) for ids in blocks) for name, blocks in mesh.cell_sets.items()}
    assert counts["SOLEUS_L"] == len(soleus.tets) and counts["TIBIA_L"] == len(model.get("tibia_l").tets)
    assert counts["SOLEUS_L_TENDON"] == result.parts["soleus_l"]["tendon_elements"] > 0
    assert counts["SOFT_TISSUE"] == len(soleus.tets) == asm.elem_start[-1] - asm.elem_start[1]
    assert len(elements) == result.elements and len(nodes) == result.nodes


def test_only_the_calculix_flavour_has_calculix_keywords_and_ccx_solves_both(tmp_path):
    model = hanging_model()
    u = {}
    for job, options in (("calculix", {}), ("spooles", {"solver": "SPOOLES"}), ("abaqus", {"flavour": "abaqus"})):
        write_inp(tmp_path / f"{job}.inp", model, **options)
        text = (tmp_path / f"{job}.inp").read_text().upper()
        assert ("SOLVER=" in text) == (job != "abaqus")
        proc = run_ccx(tmp_path, job)
        assert proc.returncode == 0 and "*ERROR" not in proc.stdout, (proc.stdout + proc.stderr)[-2000:]
        disp = read_frd_displacements(tmp_path / f"{job}.frd")
        u[job] = np.array([disp[k] for k in sorted(disp)])
    # the abaqus flavour gets ccx's default direct solver: the same answer as SPOOLES asked by name
    assert np.abs(u["abaqus"]).max() > 0
    assert np.allclose(u["abaqus"], u["spooles"], rtol=0, atol=1e-6 * np.abs(u["spooles"]).max())
    # the default iterative solver agrees on the sag (its lateral sway of the stiff tendon
    # end is not converged to the direct answer, so only the axial component is compared)
    assert u["calculix"][:, 2].min() == pytest.approx(u["abaqus"][:, 2].min(), rel=0.01)
    with pytest.raises(SinewError, match="CalculiX choice"):
        write_inp(tmp_path / "x.inp", model, flavour="abaqus", solver="SPOOLES")
    with pytest.raises(SinewError, match="unknown .inp flavour"):
        write_inp(tmp_path / "x.inp", model, flavour="nastran")


def test_meshio_and_vtk_read_the_phantom_exports_with_sinews_node_sets(tmp_path, phantom):
    """Phantom parts with node sets from the hulls: every part's cells and every node set of
    every part come out of the .vtu (meshio and VTK) and the .inp (meshio) as Sinew has them."""
    meshio = _meshio()
    from core.fe_model import FEModel, Part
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
    write_vtu(tmp_path / "p.vtu", model)
    write_inp(tmp_path / "p.inp", model, flavour="abaqus")
    n_sets = sum(len(ids) > 0 for p in parts for ids in p.node_sets.values())
    assert n_sets >= 4

    mesh = meshio.read(tmp_path / "p.vtu")
    grid = _vtk_reader(tmp_path / "p.vtu")
    from vtkmodules.util.numpy_support import vtk_to_numpy

    vtk_object_id = vtk_to_numpy(grid.GetCellData().GetArray("object_id"))
    assert np.array_equal(vtk_object_id, mesh.cell_data["object_id"][0])
    names = id_names(mesh.field_data, "object_id")
    assert names == [p.name for p in parts]
    for i, part in enumerate(parts):
        assert (vtk_object_id == i).sum() == len(part.tets) > 0
        for key, ids in part.node_sets.items():
            if not len(ids):
                continue
            vtk_marks = vtk_to_numpy(grid.GetPointData().GetArray(f"nodeset_{key}"))
            assert np.array_equal(vtk_marks, mesh.point_data[f"nodeset_{key}"])
            mine = np.unique(mesh.cells[0].data[mesh.cell_data["object_id"][0] == i])
            marked = mine[vtk_marks[mine] == 1]
            assert np.allclose(_sorted_rows(mesh.points[marked]), _sorted_rows(part.nodes[ids])), (part.name, key)

    inp = meshio.read(tmp_path / "p.inp", file_format="abaqus")
    assert sum(len(b.data) for b in inp.cells) == sum(len(p.tets) for p in parts)
    assert all(len(s) > 0 for s in inp.point_sets.values())
    for part in parts:
        for key, ids in part.node_sets.items():
            if key.startswith("attachment:") and len(ids):
                name = f"{part.name}_ATTACH_{key.split(':', 1)[1]}".upper()
                got = inp.points[inp.point_sets[name]]
                assert np.allclose(_sorted_rows(got), _sorted_rows(part.nodes[ids])), name
    bones = np.vstack([p.nodes for p in parts if p.role == "bone"])
    attached = [
        p.nodes[
            np.unique(
                np.concatenate([ids for k, ids in p.node_sets.items() if k.startswith("attachment:")] or [[]]).astype(
                    int
                )
            )
        ]
        for p in parts
        if p.role != "bone"
    ]
    expected = np.vstack([bones, *attached])
    assert np.allclose(_sorted_rows(inp.points[inp.point_sets["FIXED"]]), _sorted_rows(expected))
