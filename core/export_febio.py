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
- Loads: a constant body load (gravity) on every soft-tissue domain, ramped by load curve 1.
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
from .fe_model import (ATTACHMENT, STAGE, TENDON, ExportResult, format_rows, id_lines,
                       prepare_solver_model, safe_name, solver_notes, summarize,
                       tet_volumes)
from .atomic import atomic_write
from .repair import CUT_PREFIX as CUT
from .tetmesh import tet_boundary_faces

TIME_STEPS = 10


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
    n = np.cross(nodes[faces[:, 1]] - nodes[faces[:, 0]], nodes[faces[:, 2]] - nodes[faces[:, 0]])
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


def _control():
    c = ET.Element("Control")
    _sub(c, "analysis", "STATIC")
    _sub(c, "time_steps", TIME_STEPS)
    _sub(c, "step_size", 1.0 / TIME_STEPS)
    _sub(c, "plot_zero_state", 1)
    ts = _sub(c, "time_stepper", type="default")
    _sub(ts, "max_retries", 5)
    _sub(ts, "opt_iter", 11)
    _sub(ts, "dtmin", 1e-4)
    _sub(ts, "dtmax", 1.0 / TIME_STEPS)
    s = _sub(c, "solver", type="solid")
    _sub(s, "symmetric_stiffness", "symmetric")
    _sub(s, "max_refs", 25)
    _sub(s, "qn_method", type="BFGS")
    return c


def write_feb(path, model):
    """Write ``model`` to ``path`` (.feb); return an ExportResult of what was written."""
    asm, left_out = prepare_solver_model(model)
    mats = model.materials
    names = {"material": set(), "mesh": set()}

    def unique(name, space="mesh"):
        if name in names[space]:
            raise SinewError(f"FEBio {space} name {name!r} would be defined twice", obj=model.name, stage=STAGE)
        names[space].add(name)
        return name

    # materials: soft roles in use, then one rigid body per bone
    material = ET.Element("Material")
    mat_name = {}
    soft_roles = sorted({r for i, p in enumerate(asm.parts) if p.soft
                         for r in ([p.role] if asm.n_body[i] else []) + ([TENDON] if len(asm.tendon(i)) else [])})
    for role in soft_roles:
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

    domains = ET.Element("MeshDomains")
    boundary = ET.Element("Boundary")
    rigid = ET.Element("Rigid")
    loads = ET.Element("Loads")
    bound_twice = 0
    gravity_body_force = 0.0 - np.asarray(model.gravity, dtype=np.float64)

    with atomic_write(path, "w") as fh:
        fh.write('<?xml version="1.0" encoding="ISO-8859-1"?>\n')
        fh.write(f"<!-- Sinew export of {safe_name(model.name)}: units mm, N, MPa, tonne/mm^3, s -->\n")
        fh.write('<febio_spec version="4.0">\n')
        for name, why in left_out.items():
            fh.write(f"  <!-- left out, unconstrained: {safe_name(name)} ({why}) -->\n")
        fh.write('  <Module type="solid"/>\n')
        fh.write(_xml(_control()))
        glob = ET.Element("Globals")
        const = _sub(glob, "Constants")
        for k in ("T", "R", "Fc"):
            _sub(const, k, 0)
        fh.write(_xml(glob))
        fh.write(_xml(material))

        fh.write("  <Mesh>\n")
        node_sets, surfaces = [], []
        bound = np.zeros(len(asm.nodes), dtype=bool)  # parts own disjoint node ranges
        for i, p in enumerate(asm.parts):
            base = safe_name(p.name)
            lo, hi = asm.node_start[i], asm.node_start[i + 1]
            fh.write(f'    <Nodes name="{unique(base + "_nodes")}">\n')
            rows = np.column_stack([np.arange(lo + 1, hi + 1), asm.nodes[lo:hi]])
            for text in format_rows('      <node id="%d">%.12g,%.12g,%.12g</node>\n', rows):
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
                _sub(domains, "SolidDomain", name=part_name, mat=mat_name[role])
                bl = _sub(loads, "body_load", name=f"gravity_{part_name}", type="const", elem_set=part_name)
                for axis, value in zip("xyz", gravity_body_force):
                    _sub(bl, axis, f"{value:.12g}", lc=1)
            if p.role == "bone":
                fc = _sub(rigid, "rigid_bc", name=f"fix_{base}", type="rigid_fixed")
                _sub(fc, "rb", rigid_name[p.name])
                for dof in ("Rx", "Ry", "Rz", "Ru", "Rv", "Rw"):
                    _sub(fc, f"{dof}_dof", 1)
            for key, ids in asm.node_sets[i].items():
                if not len(ids):
                    continue
                if key.startswith(ATTACHMENT):
                    bone = key[len(ATTACHMENT):]
                    set_name = unique(f"{base}_attach_{safe_name(bone)}")
                    node_sets.append((set_name, ids))
                    if not p.soft:
                        continue
                    # a node can belong to one rigid body only: the first attachment keeps it
                    fresh = ids[~bound[ids]]
                    bound_twice += len(ids) - len(fresh)
                    bound[fresh] = True
                    if not len(fresh):
                        continue
                    if len(fresh) < len(ids):
                        node_sets.append((unique(set_name + "_bound"), fresh))
                        set_name += "_bound"
                    bc = _sub(boundary, "bc", name=f"bind_{base}_{safe_name(bone)}", node_set=set_name,
                              type="rigid")
                    _sub(bc, "rb", rigid_name[bone])
                else:
                    name = f"{base}_tendon_nodes" if key == TENDON else f"{base}_{safe_name(key)}"
                    node_sets.append((unique(name), ids))
                    if key.startswith(CUT):
                        facets = _cut_faces(asm.nodes, asm.elements[np.concatenate([asm.body(i), asm.tendon(i)])],
                                            ids)
                        if len(facets):
                            surfaces.append((unique(name + "_surface"), facets))
        for name, ids in node_sets:
            fh.write(f'    <NodeSet name="{name}">\n')
            fh.write(",\n".join(id_lines(ids + 1, 16, ",", "      ")) + "\n    </NodeSet>\n")
        for name, facets in surfaces:
            fh.write(f'    <Surface name="{name}">\n')
            rows = np.column_stack([np.arange(1, len(facets) + 1), facets + 1])
            for text in format_rows('      <tri3 id="%d">%d,%d,%d</tri3>\n', rows):
                fh.write(text)
            fh.write("    </Surface>\n")
        fh.write("  </Mesh>\n")

        for section in (domains, boundary, rigid, loads):
            if len(section):
                fh.write(_xml(section))
        load_data = ET.Element("LoadData")
        lc = _sub(load_data, "load_controller", id=1, name="gravity_ramp", type="loadcurve")
        _sub(lc, "interpolate", "LINEAR")
        _sub(lc, "extend", "CONSTANT")
        pts = _sub(lc, "points")
        _sub(pts, "pt", "0,0")
        _sub(pts, "pt", "1,1")
        fh.write(_xml(load_data))
        output = ET.Element("Output")
        plot = _sub(output, "plotfile", type="febio")
        for var in ("displacement", "stress", "relative volume"):
            _sub(plot, "var", type=var)
        fh.write(_xml(output))
        fh.write("</febio_spec>\n")

    notes = ["attachment nodes bound to their bone's rigid body; bones rigid_fixed",
             "gravity as a const body load, written as -g (FEBio's sign convention)"] + solver_notes(asm)
    if bound_twice:
        notes.append(f"{bound_twice} nodes in two attachment sets bound to the first bone only")
    return ExportResult("febio", str(Path(path)), int(len(asm.nodes)), int(len(asm.elements)),
                        summarize(asm), left_out, notes)
