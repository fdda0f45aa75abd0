"""FEBio ``.feb`` export, ``febio_spec version="4.0"``: one part per object, a gravity step.

Layout (FEBio 4.0 user manual, chapter 3):
- Material: one neo-Hookean material per soft-tissue role in use (``muscle``, ``tendon``, ...)
  and one ``rigid body`` material per bone (``<bone>_rigid``; in FEBio a rigid body *is*
  its material, so bones must not share one).
- Mesh: per part a ``Nodes`` section (``<part>_nodes``) and an ``Elements type="tet4"``
  section for its non-tendon elements (``<part>``) and one for its tendon elements
  (``<part>_tendon``); NodeSets ``<part>_attach_<bone>`` and ``<part>_tendon_nodes``; for each
  cut of the scan's field of view (``cut:<n>``, core.repair) a NodeSet ``<part>_cut_<n>`` and a
  Surface of the same name (the tet faces on the cut) to put a boundary condition or load on.
- MeshDomains: one SolidDomain per Elements section, bound to its material by name.
- Boundary: each attachment node set bound to its bone's rigid body (``bc type="rigid"``).
- Rigid: every bone fixed in all six rigid degrees of freedom (``rigid_fixed``).
- Muscle: ``FEModel.muscle_material``: ``trans iso Mooney-Rivlin`` (uncoupled, c1 = mu / 2 and
  k from the muscle's E and v, an exponential fibre law of initial slope ``FEModel.fibre_modulus``
  with Blemker's exponent 6.6) with per-element fibres as ``MeshData`` / ``ElementData
  type="mat_axis"`` (local axis a = the fibre; the material's fiber is (1,0,0) in that system);
  or neo-Hookean.
- Interfaces (core.interfaces): per interface two Surfaces ``if_<name>_primary`` /
  ``_secondary``, a SurfacePair ``if_<name>`` and a ``sliding-elastic``
  contact (penalty with auto-penalty, symmetric stiffness: the skyline solver is symmetric) or a
  ``tied-facet-on-facet`` one (penalty 0.5 E / h of the softer side, ``gap_offset`` on: tied at
  the gap the faces start with, not pulled across it). FEBio's ``tied-elastic`` ended in negative
  jacobians on a cartilage block tied across the 1 mm gap to a rigid bone, with every penalty tried
  (0.1-10, with and without auto-penalty).
- Control: the solver reorders the equations (``optimize_bw``): FEBio's skyline solver's time
  grows with the profile of the matrix.
- Loads: a constant body load (gravity) on every soft-tissue domain, ramped by load curve 1.
- Steps: with ``FEModel.bone_step`` a second step moves that bone (``rigid_displacement`` along
  load curve 2, zero in step 1) with gravity still on; its rotations stay fixed.
- Output: the plot file, and log files ``<stem>_rigid.txt`` (rigid body forces Fx;Fy;Fz and
  positions x;y;z per time step) and ``<stem>_nodes.txt`` (ux;uy;uz of every node).
  FEBio's ``const`` body load enters the residual with the opposite sign of the physical
  body force per mass (FEElasticSolidDomain::ElementBodyForce subtracts it like the
  internal force), so gravity g is written as -g.

Nodes and elements are numbered from 1, contiguously, in the Assembly order shared with the
other exporters. Parts a static solve cannot hold are not written (XML comment + report).
Names are made XML/solver-safe with :func:`core.fe_model.safe_name`.
"""

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .errors import SinewError
from .fe_model import (
    ATTACHMENT,
    STAGE,
    TENDON,
    ExportResult,
    FEModel,
    Material,
    attachment_binding,
    format_rows,
    id_lines,
    prepare_solver_model,
    safe_name,
    solver_interfaces,
    solver_notes,
    summarize,
    tet_volumes,
)
from .atomic import atomic_write
from .mesh import cross
from .repair import CUT_PREFIX as CUT
from .tetmesh import tet_boundary_faces

TIME_STEPS = 10
FIBRE_EXPONENT = 6.6  # Blemker's P2: how fast passive fibre stress stiffens with stretch
FIBRE_STRAIGHT = 1.4  # fibre stretch beyond which the fibre law is linear (lam_max)


def muscle_constants(material: Material, fibre_modulus: float) -> tuple[float, float, float, float]:
    """Shear modulus, bulk modulus (MPa) from E, v; the exponential fibre law's scale c3 (so that
    its initial slope c3 * c4 is ``fibre_modulus``) and the slope c5 beyond lam_max (continuous)."""
    mu = material.E / (2.0 * (1.0 + material.v))
    k = material.E / (3.0 * (1.0 - 2.0 * material.v))
    c3 = fibre_modulus / FIBRE_EXPONENT
    c5 = c3 * FIBRE_EXPONENT * np.exp(FIBRE_EXPONENT * (FIBRE_STRAIGHT - 1.0))
    return mu, k, c3, c5


def _muscle_material(parent, mat_id, name, kind, material, fibre_modulus):
    mu, k, c3, c5 = muscle_constants(material, fibre_modulus)
    el = _sub(parent, "material", id=mat_id, name=name, type=kind)
    _sub(el, "density", f"{material.density:.12g}")
    _sub(el, "fiber", "1,0,0", type="vector")  # in the element's mat_axis: along a, the fibre
    for tag, value in (
        ("c1", mu / 2.0),
        ("c2", 0.0),
        ("c3", c3),
        ("c4", FIBRE_EXPONENT),
        ("c5", c5),
        ("lam_max", FIBRE_STRAIGHT),
        ("k", k),
    ):
        _sub(el, tag, f"{value:.12g}")
    return el


def _perpendicular(a):
    """Unit vectors perpendicular to the unit rows of ``a``."""
    e = np.zeros_like(a)
    e[np.arange(len(a)), np.argmin(np.abs(a), axis=1)] = 1.0
    d = cross(a, e)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


SLIDING = (
    ("laugon", 0),
    ("tolerance", 0.2),
    ("gaptol", 0),
    ("penalty", 1),
    ("auto_penalty", 1),
    ("two_pass", 0),
    ("search_tol", 0.01),
    ("symmetric_stiffness", 1),
    ("tension", 0),
    ("fric_coeff", 0),
)
# gap_offset 1: tie the faces at the gap they start with. Without it the tie pulls the primary onto
# the secondary across the up to 2 mm gap overlap removal leaves, a force independent of the load:
# on the real knee the patellar cartilage (gap up to 2 mm, penalty 6.5) inverted 16 tets in the first
# iteration at every time step down to 0.017. search_tol 0.01 made the tie singular (negative jacobians).
TIED = (("laugon", 0), ("tolerance", 0.1), ("gap_offset", 1))
# tied penalty: this many times the softer side's E over its median edge (N/mm^3). With gap_offset the
# medial tibial cartilage of the real knee (1377 faces, E 1 MPa, h 1.1 mm) still inverted 3 tets in the
# first iteration at 2.5 and 10 E / h, and solved at 1, 0.5 and 0.05 E / h.
TIED_PENALTY = 0.5


def _cut_faces(nodes, tets, node_ids):
    """Outward boundary faces of ``tets`` on a cut: all three nodes in ``node_ids`` and facing
    within 30 degrees of the set's best-fit plane (the set, a grown hull's nodes, also holds
    nodes of the side wall just next to the rim)."""
    faces = tet_boundary_faces(tets)
    member = np.zeros(len(nodes), dtype=bool)
    member[node_ids] = True
    faces = faces[member[faces].all(axis=1)]
    if len(faces) == 0:
        return faces
    p = nodes[np.unique(faces)]
    d = p - p.mean(axis=0)
    plane_normal = np.linalg.eigh(d.T @ d)[1][:, 0]
    n = cross(nodes[faces[:, 1]] - nodes[faces[:, 0]], nodes[faces[:, 2]] - nodes[faces[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return faces[np.abs(n @ plane_normal) > np.cos(np.radians(30.0))]


def _sub(parent, tag, text=None, **attrib):
    el = ET.SubElement(parent, tag, {k: str(v) for k, v in attrib.items()})
    if text is not None:
        el.text = str(text)
    return el


def _xml(el):
    ET.indent(el, space="  ", level=1)
    return "  " + ET.tostring(el, encoding="unicode") + "\n"


def _vec(v):
    return ",".join(f"{x:.12g}" for x in v)


def _control(step_size=1.0 / TIME_STEPS):
    c = ET.Element("Control")
    _sub(c, "analysis", "STATIC")
    _sub(c, "time_steps", TIME_STEPS)
    _sub(c, "step_size", step_size)
    _sub(c, "plot_zero_state", 1)
    ts = _sub(c, "time_stepper", type="default")
    _sub(ts, "max_retries", 5)
    _sub(ts, "opt_iter", 11)
    _sub(ts, "dtmin", 1e-4)
    _sub(ts, "dtmax", step_size)
    s = _sub(c, "solver", type="solid")
    _sub(s, "symmetric_stiffness", "symmetric")
    _sub(s, "max_refs", 25)
    # reorder the equations for the skyline solver: on the real knee's medial tibial cartilage its
    # profile fell from 2.3M to 0.70M entries and the time in the linear solver from 79 s to 10 s
    _sub(s, "optimize_bw", 1)
    _sub(s, "qn_method", type="BFGS")
    return c


def write_feb(path: Path | str, model: FEModel) -> ExportResult:
    """Write ``model`` to ``path`` (.feb); return an ExportResult of what was written."""
    path = Path(path)
    asm, left_out = prepare_solver_model(model)
    mats = model.materials
    names = {"material": set(), "mesh": set()}

    def unique(name, space="mesh"):
        if name in names[space]:
            raise SinewError(f"FEBio {space} name {name!r} would be defined twice", obj=model.name, stage=STAGE)
        names[space].add(name)
        return name

    anisotropic = model.muscle_material != "neo-Hookean"
    # materials: soft roles in use (muscle with fibres anisotropic), then one rigid body per bone
    material = ET.Element("Material")
    mat_name = {}
    uses = set()
    for i, p in enumerate(asm.parts):
        if not p.soft:
            continue
        if asm.n_body[i]:
            uses.add("muscle_fibres" if p.role == "muscle" and anisotropic and p.fibres is not None else p.role)
        if len(asm.tendon(i)):
            uses.add(TENDON)
    for role in sorted(uses):
        if role == "muscle_fibres":
            mat_name[role] = unique("muscle" if "muscle" not in uses else "muscle_fibres", "material")
            _muscle_material(
                material, len(mat_name), mat_name[role], model.muscle_material, mats["muscle"], model.fibre_modulus
            )
            continue
        m = mats[role]
        mat_name[role] = unique(safe_name(role), "material")
        el = _sub(material, "material", id=len(mat_name), name=mat_name[role], type="neo-Hookean")
        _sub(el, "density", f"{m.density:.12g}")
        _sub(el, "E", f"{m.E:.12g}")
        _sub(el, "v", f"{m.v:.12g}")
    rigid_name = {}
    for i, p in enumerate(asm.parts):
        if p.role != "bone":
            continue
        el_ids = np.arange(asm.elem_start[i], asm.elem_start[i + 1])
        tet = asm.elements[el_ids]
        vol = tet_volumes(asm.nodes, tet)
        com = (asm.nodes[tet].mean(axis=1) * vol[:, None]).sum(axis=0) / vol.sum()
        rigid_name[p.name] = unique(safe_name(p.name) + "_rigid", "material")
        n = len(mat_name) + len(rigid_name)
        el = _sub(material, "material", id=n, name=rigid_name[p.name], type="rigid body")
        _sub(el, "density", f"{mats['bone'].density:.12g}")
        _sub(el, "center_of_mass", _vec(com))

    moved = model.bone_step if model.bone_step and model.bone_step[0] in rigid_name else None
    domains = ET.Element("MeshDomains")
    boundary = ET.Element("Boundary")
    rigid = ET.Element("Rigid")
    loads = ET.Element("Loads")
    contact = ET.Element("Contact")
    mesh_data = []  # text of each fibred domain's ElementData
    gravity_body_force = 0.0 - np.asarray(model.gravity, dtype=np.float64)
    bone_of, bound_twice = attachment_binding(asm)
    interfaces = solver_interfaces(model, asm)

    with atomic_write(path, "w") as fh:
        fh.write('<?xml version="1.0" encoding="ISO-8859-1"?>\n')
        fh.write(f"<!-- Sinew export of {safe_name(model.name)}: units mm, N, MPa, tonne/mm^3, s -->\n")
        fh.write('<febio_spec version="4.0">\n')
        for name, why in left_out.items():
            fh.write(f"  <!-- left out, unconstrained: {safe_name(name)} ({why}) -->\n")
        fh.write('  <Module type="solid"/>\n')
        if not moved:
            fh.write(_xml(_control()))
        glob = ET.Element("Globals")
        const = _sub(glob, "Constants")
        for k in ("T", "R", "Fc"):
            _sub(const, k, 0)
        fh.write(_xml(glob))
        fh.write(_xml(material))

        fh.write("  <Mesh>\n")
        node_sets, surfaces = [], []
        for i, p in enumerate(asm.parts):
            base = safe_name(p.name)
            lo, hi = asm.node_start[i], asm.node_start[i + 1]
            fh.write(f'    <Nodes name="{unique(base + "_nodes")}">\n')
            rows = np.column_stack([np.arange(lo + 1, hi + 1), asm.nodes[lo:hi]])
            for text in format_rows('      <node id="%d">%.9f,%.9f,%.9f</node>\n', rows):
                fh.write(text)
            fh.write("    </Nodes>\n")
            for elems, suffix, role in ((asm.body(i), "", p.role), (asm.tendon(i), "_tendon", TENDON)):
                if not len(elems):
                    continue
                part_name = unique(base + suffix)
                fh.write(f'    <Elements type="tet4" name="{part_name}">\n')
                rows = np.column_stack([elems + 1, asm.elements[elems] + 1])
                for text in format_rows('      <elem id="%d">%d,%d,%d,%d</elem>\n', rows):
                    fh.write(text)
                fh.write("    </Elements>\n")
                if p.role == "bone":
                    _sub(domains, "SolidDomain", name=part_name, mat=rigid_name[p.name])
                    continue
                fibred = role == "muscle" and anisotropic and p.fibres is not None
                _sub(domains, "SolidDomain", name=part_name, mat=mat_name["muscle_fibres" if fibred else role])
                if fibred:
                    mesh_data.append(_fibre_data(part_name, p, asm, i, elems))
                bl = _sub(loads, "body_load", name=f"gravity_{part_name}", type="const", elem_set=part_name)
                for axis, value in zip("xyz", gravity_body_force):
                    _sub(bl, axis, f"{value:.12g}", lc=1)
            if p.role == "bone":
                _rigid_bcs(rigid, base, rigid_name[p.name], moved[1] if moved and moved[0] == p.name else None)
            for key, ids in asm.node_sets[i].items():
                if not len(ids):
                    continue
                if key.startswith(ATTACHMENT):
                    bone = key[len(ATTACHMENT) :]
                    set_name = unique(f"{base}_attach_{safe_name(bone)}")
                    node_sets.append((set_name, ids))
                    if not p.soft:
                        continue
                    # a node can belong to one rigid body only: the first attachment keeps it
                    fresh = ids[bone_of[ids] == [q.name for q in asm.parts].index(bone)]
                    if not len(fresh):
                        continue
                    if len(fresh) < len(ids):
                        node_sets.append((unique(set_name + "_bound"), fresh))
                        set_name += "_bound"
                    bc = _sub(boundary, "bc", name=f"bind_{base}_{safe_name(bone)}", node_set=set_name, type="rigid")
                    _sub(bc, "rb", rigid_name[bone])
                else:
                    name = f"{base}_tendon_nodes" if key == TENDON else f"{base}_{safe_name(key)}"
                    node_sets.append((unique(name), ids))
                    if key.startswith(CUT):
                        facets = _cut_faces(asm.nodes, asm.elements[np.concatenate([asm.body(i), asm.tendon(i)])], ids)
                        if len(facets):
                            surfaces.append((unique(name + "_surface"), facets))
        pairs = []
        for face, primary, secondary in interfaces:
            base = "if_" + safe_name(face.name)
            surfaces.append((unique(base + "_primary"), primary[0]))
            surfaces.append((unique(base + "_secondary"), secondary[0]))
            pairs.append((unique(base), base + "_primary", base + "_secondary"))
            el = _sub(
                contact,
                "contact",
                name=base,
                surface_pair=base,
                type="tied-facet-on-facet" if face.kind == "tied" else "sliding-elastic",
            )
            for tag, value in TIED if face.kind == "tied" else SLIDING:
                _sub(el, tag, value)
            if face.kind == "tied":
                _sub(el, "penalty", f"{_tied_penalty(asm, face, primary, mats):.6g}")
        for name, ids in node_sets:
            fh.write(f'    <NodeSet name="{name}">\n')
            fh.write(",\n".join(id_lines(ids + 1, 16, ",", "      ")) + "\n    </NodeSet>\n")
        for name, facets in surfaces:
            fh.write(f'    <Surface name="{name}">\n')
            rows = np.column_stack([np.arange(1, len(facets) + 1), facets + 1])
            for text in format_rows('      <tri3 id="%d">%d,%d,%d</tri3>\n', rows):
                fh.write(text)
            fh.write("    </Surface>\n")
        for name, primary, secondary in pairs:
            fh.write(
                f'    <SurfacePair name="{name}">\n      <primary>{primary}</primary>\n'
                f"      <secondary>{secondary}</secondary>\n    </SurfacePair>\n"
            )
        fh.write("  </Mesh>\n")

        if len(domains):
            fh.write(_xml(domains))
        if mesh_data:
            fh.write("  <MeshData>\n" + "".join(mesh_data) + "  </MeshData>\n")
        for section in (boundary, rigid, loads, contact):
            if len(section):
                fh.write(_xml(section))
        if moved:
            steps = ET.Element("Step")
            for k, label in ((1, "gravity"), (2, f"move_{safe_name(moved[0])}")):
                step = _sub(steps, "step", id=k, name=label)
                step.append(_control())
            fh.write(_xml(steps))
        load_data = ET.Element("LoadData")
        lc = _sub(load_data, "load_controller", id=1, name="gravity_ramp", type="loadcurve")
        _sub(lc, "interpolate", "LINEAR")
        _sub(lc, "extend", "CONSTANT")
        pts = _sub(lc, "points")
        _sub(pts, "pt", "0,0")
        _sub(pts, "pt", "1,1")
        if moved:
            lc = _sub(load_data, "load_controller", id=2, name="bone_step", type="loadcurve")
            _sub(lc, "interpolate", "LINEAR")
            _sub(lc, "extend", "CONSTANT")
            pts = _sub(lc, "points")
            for pt in ("0,0", "1,0", "2,1"):
                _sub(pts, "pt", pt)
        fh.write(_xml(load_data))
        output = ET.Element("Output")
        plot = _sub(output, "plotfile", type="febio")
        for var in ("displacement", "stress", "relative volume"):
            _sub(plot, "var", type=var)
        logfile = _sub(output, "logfile")
        _sub(logfile, "rigid_body_data", data="Fx;Fy;Fz;x;y;z", file=f"{path.stem}_rigid.txt")
        _sub(logfile, "node_data", data="ux;uy;uz", file=f"{path.stem}_nodes.txt")
        fh.write(_xml(output))
        fh.write("</febio_spec>\n")

    notes = [
        "attachment nodes bound to their bone's rigid body; bones rigid_fixed",
        "gravity as a const body load, written as -g (FEBio's sign convention)",
    ] + solver_notes(asm)
    if bound_twice:
        notes.append(f"{bound_twice} nodes in two attachment sets bound to the first bone only")
    if interfaces:
        kinds = [f.kind for f, _, _ in interfaces]
        notes.append(
            f"{kinds.count('sliding')} sliding-elastic and {kinds.count('tied')} tied-facet-on-facet interfaces"
        )
    if anisotropic and any(p.role == "muscle" and p.fibres is not None for p in asm.parts):
        notes.append(f"muscle: {model.muscle_material} along per-element fibres (mat_axis)")
    if moved:
        notes.append(f"step 2 moves {moved[0]} by {_vec(moved[1])} mm")
    return ExportResult(
        "febio", str(path), int(len(asm.nodes)), int(len(asm.elements)), summarize(asm), left_out, notes
    )


def _tied_penalty(asm, face, primary, mats):
    """FEBio's facet-on-facet tie has no auto-penalty: scale it to the tissue and the mesh."""
    role_of = {p.name: p.role for p in asm.parts}
    soft = [mats[role_of[n]].E for n in (face.primary.part, face.secondary.part) if role_of[n] != "bone"]
    corners = asm.nodes[primary[0]]
    edge = float(np.median(np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1)))
    return TIED_PENALTY * min(soft) / max(edge, 1e-6)


def _rigid_bcs(rigid, base, rb, displacement):
    """A fixed bone; with ``displacement`` (3,) mm its translations follow load curve 2 instead."""
    fc = _sub(rigid, "rigid_bc", name=f"fix_{base}", type="rigid_fixed")
    _sub(fc, "rb", rb)
    for dof in ("Rx", "Ry", "Rz", "Ru", "Rv", "Rw"):
        _sub(fc, f"{dof}_dof", 0 if displacement is not None and dof in ("Rx", "Ry", "Rz") else 1)
    if displacement is None:
        return
    for axis, value in zip("xyz", displacement):
        bc = _sub(rigid, "rigid_bc", name=f"move_{base}_{axis}", type="rigid_displacement")
        _sub(bc, "rb", rb)
        _sub(bc, "dof", axis)
        _sub(bc, "value", f"{value:.12g}", lc=2)
        _sub(bc, "relative", 0)


def _fibre_data(elem_set, part, asm, i, elems):
    """``ElementData type="mat_axis"`` of one muscle domain as text: a = fibre, d perpendicular to
    it, ``lid`` = position in the domain's element list (formatted in bulk: an element tree of
    the lower leg's 140k muscle elements took 14 s)."""
    local = np.empty(len(part.tets), dtype=np.int64)
    local[asm.elem_maps[i] - asm.elem_start[i]] = np.arange(len(part.tets))
    a = part.fibres[local[elems - asm.elem_start[i]]]
    rows = np.column_stack([np.arange(1, len(a) + 1), a, _perpendicular(a)])
    elem = '      <elem lid="%d">\n        <a>%.9f,%.9f,%.9f</a>\n        <d>%.9f,%.9f,%.9f</d>\n      </elem>\n'
    return (
        f'    <ElementData type="mat_axis" elem_set="{elem_set}">\n'
        + "".join(format_rows(elem, rows))
        + "    </ElementData>\n"
    )
