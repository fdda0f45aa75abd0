"""Abaqus / CalculiX ``.inp`` export: C3D4 tets, one element set per part, a gravity step.

Two flavours of the same model: ``"calculix"`` (default) picks CalculiX's equation solver with
``*STATIC, SOLVER=...``, a parameter Abaqus does not have; ``"abaqus"`` writes only keywords
and parameters both programs accept (Abaqus's default direct solver; ccx solves it too).
Sets are written as id lists, never as lists of other sets, so that readers which do not
resolve set names (meshio) still get every member.

Mechanics, equivalent to the FEBio export: bones are fixed (every bone node, all three
translations); attachment nodes are fixed in place too, which is what binding them to a
fixed rigid bone does. Soft tissue is linear elastic with the small-strain E and v of its
neo-Hookean default (one linear *STATIC increment); bones get a stiff elastic material only
so that every element has a section. Parts a static solve cannot hold
(:meth:`FEModel.constraint_problems`) are not written; the header comments name them.

Muscle with fibres (``FEModel.muscle_material`` not neo-Hookean): a transversely isotropic linear
material (``*ELASTIC, TYPE=ENGINEERING CONSTANTS``: E along the fibre = the muscle's E plus
``FEModel.fibre_modulus``, the muscle's E and v across), oriented per element by a
``*DISTRIBUTION`` of local systems (local x = the fibre) that ``*ORIENTATION, NAME=FIBRES`` names
and the muscle's ``*SOLID SECTION`` uses.

Interfaces (core.interfaces): element-face surfaces ``IF_<n>_P`` / ``IF_<n>_S`` (``element,
S<face>``); sliding ones a ``*CONTACT PAIR, TYPE=SURFACE TO SURFACE`` (slave: primary) with a
``*SURFACE INTERACTION`` of linear pressure-overclosure (penalty 10 E / h of the softer side),
tied ones a ``*TIE`` whose slave is the primary patch's nodes that no boundary condition holds
and no earlier tie has taken (CalculiX refuses a node that is both). Steps use increments of 0.25
when there are contact pairs.

With ``FEModel.bone_step`` a second ``*STEP`` prescribes that bone's displacement on the node set
``MOVED`` (the bone's nodes and the soft nodes bound to it); both steps print the reaction force
on ``MOVED`` (``*NODE PRINT ... TOTALS=ONLY``, RF) to the ``.dat`` file.

Names: CalculiX upper-cases names and allows 80 characters; part ``soleus_l`` gives element
sets ``SOLEUS_L`` (all), ``SOLEUS_L_BODY``, ``SOLEUS_L_TENDON`` and node sets ``SOLEUS_L_N``,
``SOLEUS_L_ATTACH_TIBIA_L``, ``SOLEUS_L_TENDON_N``. Data lines stay under 132 characters.
"""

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
)
from .atomic import atomic_write
from .mesh import cross
from .parameters import BY_NAME

MAX_NAME = 80
SOLVERS = ("ITERATIVE CHOLESKY", "SPOOLES", "PARDISO", "ITERATIVE SCALING")
#: the parameter table's (core.parameters ``inp_flavour``)
FLAVOURS = BY_NAME["inp_flavour"].choices
IDS_PER_LINE = 10  # 10 ids of up to 10 digits plus ", " stay under ccx's 132-character lines
CCX_FACE = np.array([3, 4, 2, 1])  # row of core.tetmesh.TET_FACES -> C3D4 face S1..S4
CONTACT_PENALTY = 10.0  # pressure-overclosure slope: this many times E / edge length


def transverse_constants(material: Material, fibre_modulus: float) -> tuple[float, ...]:
    """Engineering constants (E1, E2, E3, v12, v13, v23, G12, G13, G23) of a material stiffer by
    ``fibre_modulus`` along local x; raises SinewError when they are not positive definite."""
    e, v = material.E, material.v
    e1 = e + fibre_modulus
    g = e / (2.0 * (1.0 + v))
    compliance = np.array([[1 / e1, -v / e1, -v / e1], [-v / e1, 1 / e, -v / e], [-v / e1, -v / e, 1 / e]])
    if np.linalg.eigvalsh(compliance).min() <= 0:
        raise SinewError(
            f"muscle E {e} MPa, v {v} with fibre modulus {fibre_modulus} MPa give no stable "
            "transversely isotropic material; lower muscle_fibre_modulus or v",
            stage=STAGE,
        )
    return (e1, e, e, v, v, v, g, g, g)


def _name(*pieces):
    name = "_".join(safe_name(p) for p in pieces).upper()
    if len(name) > MAX_NAME:
        raise SinewError(f"CalculiX name {name!r} is longer than {MAX_NAME} characters", stage=STAGE)
    return name


def _id_lines(ids):
    """1-based ids, IDS_PER_LINE per line."""
    return "".join(line + "\n" for line in id_lines(np.asarray(ids) + 1, IDS_PER_LINE, ", "))


def write_inp(
    path: Path | str, model: FEModel, *, flavour: str = BY_NAME["inp_flavour"].default, solver: str | None = None
) -> ExportResult:
    """Write ``model`` to ``path`` (.inp); return an ExportResult of what was written.

    ``flavour`` is ``"calculix"`` or ``"abaqus"`` (see the module docstring). ``solver`` is
    CalculiX's *STATIC equation solver, when not given ``"ITERATIVE CHOLESKY"``, or ``"SPOOLES"`` for
    a model with interfaces. The default preconditioned conjugate gradient
    needs a fraction of a direct solver's memory and time on these models (144k tets with
    tendon elements 10^4 times stiffer than muscle: 3.5 s / 130 MB against SPOOLES's 23 s /
    1 GB, same displacements to 2e-5 mm); ``"SPOOLES"`` is the direct fallback."""
    if flavour not in FLAVOURS:
        raise SinewError(f"unknown .inp flavour {flavour!r} (one of {', '.join(FLAVOURS)})", stage=STAGE)
    if flavour == "abaqus" and solver is not None:
        raise SinewError(
            f"solver {solver!r} is a CalculiX choice; the abaqus flavour uses Abaqus's default", stage=STAGE
        )
    if flavour == "calculix":
        # the iterative solver did not converge with contact on the real lower leg (15 increments
        # of 'no convergence'); SPOOLES converged in the first
        solver = solver or ("SPOOLES" if model.interfaces else "ITERATIVE CHOLESKY")
    if flavour == "calculix" and solver not in SOLVERS:
        raise SinewError(f"unknown CalculiX solver {solver!r} (one of {', '.join(SOLVERS)})", stage=STAGE)
    asm, left_out = prepare_solver_model(model)
    mats = model.materials
    g = np.asarray(model.gravity, dtype=np.float64)
    g_mag = float(np.linalg.norm(g))

    used_names = set()

    def unique(name):
        if name in used_names:
            raise SinewError(f"CalculiX set name {name!r} would be defined twice", obj=model.name, stage=STAGE)
        used_names.add(name)
        return name

    anisotropic = model.muscle_material != "neo-Hookean"
    bone_of, _ = attachment_binding(asm)
    interfaces = solver_interfaces(model, asm)
    moved = model.bone_step if model.bone_step and model.bone_step[0] in {p.name for p in asm.parts} else None
    sections, soft_elements, fixed_nodes, fibred = [], [], [], []
    moved_nodes = None
    with atomic_write(path, "w") as fh:
        fh.write(f"** Sinew export of {safe_name(model.name)}: units mm, N, MPa, tonne/mm^3, s\n")
        fh.write("** bones and attachment nodes fixed; soft tissue linear elastic; gravity step\n")
        for name, why in left_out.items():
            fh.write(f"** left out of the solve, unconstrained: {safe_name(name)} ({why})\n")
        fh.write(f"*HEADING\nSinew model {safe_name(model.name)}\n")
        fh.write("*NODE\n")
        for text in format_rows(
            "%d, %.9f, %.9f, %.9f\n", np.column_stack([np.arange(1, len(asm.nodes) + 1), asm.nodes])
        ):
            fh.write(text)
        # NALL as its own *NSET: meshio ignores the NSET parameter of *NODE
        fh.write(f"*NSET, NSET={unique('NALL')}, GENERATE\n1, {len(asm.nodes)}, 1\n")

        for i, p in enumerate(asm.parts):
            base = unique(_name(p.name))
            groups = [("BODY", asm.body(i), p.role), ("TENDON", asm.tendon(i), TENDON)]
            for suffix, elems, role in groups:
                if not len(elems):
                    continue
                elset = unique(_name(p.name, suffix))
                fh.write(f"*ELEMENT, TYPE=C3D4, ELSET={elset}\n")
                rows = np.column_stack([elems + 1, asm.elements[elems] + 1])
                for text in format_rows("%d, %d, %d, %d, %d\n", rows):
                    fh.write(text)
                with_fibres = role == "muscle" and anisotropic and p.fibres is not None
                sections.append((elset, "MUSCLE_FIBRES" if with_fibres else role))
                if with_fibres:
                    local = np.empty(len(p.tets), dtype=np.int64)
                    local[asm.elem_maps[i] - asm.elem_start[i]] = np.arange(len(p.tets))
                    fibred.append((elems, p.fibres[local[elems - asm.elem_start[i]]]))
                if p.soft:
                    soft_elements.append(elems)
            fh.write(f"*ELSET, ELSET={base}\n" + _id_lines(np.concatenate([g[1] for g in groups])))

            nset = unique(_name(p.name, "N"))
            lo, hi = asm.node_start[i], asm.node_start[i + 1]
            fh.write(f"*NSET, NSET={nset}, GENERATE\n{lo + 1}, {hi}, 1\n")
            if p.role == "bone":
                fixed_nodes.append(np.arange(lo, hi))
                if moved and moved[0] == p.name:
                    moved_nodes = np.union1d(np.arange(lo, hi), np.flatnonzero(bone_of == i))
            for key, ids in asm.node_sets[i].items():
                if not len(ids):
                    continue
                if key.startswith(ATTACHMENT):
                    set_name = unique(_name(p.name, "ATTACH", key[len(ATTACHMENT) :]))
                    if p.soft:
                        fixed_nodes.append(np.asarray(ids))
                elif key == TENDON:
                    set_name = unique(_name(p.name, "TENDON", "N"))
                else:
                    set_name = unique(_name(p.name, key))
                fh.write(f"*NSET, NSET={set_name}\n" + _id_lines(ids))

        for role in sorted({r for _, r in sections}):
            if role == "MUSCLE_FIBRES":
                consts = transverse_constants(mats["muscle"], model.fibre_modulus)
                fh.write(
                    "*MATERIAL, NAME=MUSCLE_FIBRES\n*ELASTIC, TYPE=ENGINEERING CONSTANTS\n"
                    + ", ".join(f"{c:.12g}" for c in consts[:8])
                    + f",\n{consts[8]:.12g}\n"
                    f"*DENSITY\n{mats['muscle'].density:.12g}\n"
                )
                continue
            m = mats[role]
            fh.write(f"*MATERIAL, NAME={_name(role)}\n*ELASTIC\n{m.E:.12g}, {m.v:.12g}\n*DENSITY\n{m.density:.12g}\n")
        if fibred:
            _write_fibres(fh, fibred, flavour, unique)
        for elset, role in sections:
            fh.write(
                f"*SOLID SECTION, ELSET={elset}, MATERIAL={_name(role)}"
                + (", ORIENTATION=FIBRES\n" if role == "MUSCLE_FIBRES" else "\n")
            )

        if soft_elements:
            fh.write(f"*ELSET, ELSET={unique('SOFT_TISSUE')}\n" + _id_lines(np.concatenate(soft_elements)))
        fixed = np.unique(np.concatenate(fixed_nodes)) if fixed_nodes else np.zeros(0, np.int64)
        if len(fixed):
            fh.write(f"*NSET, NSET={unique('FIXED')}\n" + _id_lines(fixed))
            fh.write("*BOUNDARY\nFIXED, 1, 3\n")
        contacts = _write_interfaces(fh, interfaces, asm, fixed, mats, model, unique)
        if moved_nodes is not None:
            fh.write(f"*NSET, NSET={unique('MOVED')}\n" + _id_lines(moved_nodes))

        increments = "0.25, 1.0, 1e-05, 1.0\n" if contacts else ""
        static = "*STATIC" + (f", SOLVER={solver}\n" if flavour == "calculix" else "\n") + increments
        fh.write("*STEP\n" + static)
        if soft_elements and g_mag > 0:
            d = g / g_mag
            fh.write(f"*DLOAD\nSOFT_TISSUE, GRAV, {g_mag:.12g}, {d[0]:.12g}, {d[1]:.12g}, {d[2]:.12g}\n")
        printed = "*NODE PRINT, NSET=MOVED, TOTALS=ONLY\nRF\n" if moved_nodes is not None else ""
        fh.write("*NODE FILE\nU\n*EL FILE\nS\n" + printed + "*END STEP\n")
        if moved_nodes is not None:
            fh.write(
                "*STEP\n"
                + static
                + "*BOUNDARY\n"
                + "".join(f"MOVED, {k + 1}, {k + 1}, {moved[1][k]:.12g}\n" for k in range(3))
                + "*NODE FILE\nU\n*EL FILE\nS\n"
                + printed
                + "*END STEP\n"
            )

    notes = [
        "bones and attachment nodes fixed (*BOUNDARY 1-3)",
        "soft tissue linear elastic (neo-Hookean small-strain E, v)",
        f"{flavour} flavour" + (f", equation solver {solver}" if solver else ""),
    ] + solver_notes(asm)
    if interfaces:
        kinds = [f.kind for f, _, _ in interfaces]
        notes.append(f"{kinds.count('sliding')} contact pairs and {kinds.count('tied')} ties")
    if fibred:
        notes.append("muscle transversely isotropic along per-element fibres (*DISTRIBUTION)")
    if moved_nodes is not None:
        notes.append(f"step 2 moves {moved[0]} (node set MOVED, {len(moved_nodes)} nodes)")
    return ExportResult(
        "calculix", str(Path(path)), int(len(asm.nodes)), int(len(asm.elements)), summarize(asm), left_out, notes=notes
    )


def _write_fibres(fh, fibred, flavour, unique):
    """Per-element local systems: point a on the fibre, point b on a perpendicular."""
    elems = np.concatenate([e for e, _ in fibred])
    a = np.concatenate([f for _, f in fibred])
    e = np.zeros_like(a)
    e[np.arange(len(a)), np.argmin(np.abs(a), axis=1)] = 1.0
    b = cross(a, e)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    if flavour == "abaqus":
        fh.write(
            f"*DISTRIBUTION TABLE, NAME={unique('FIBRE_TABLE')}\nCOORD3D, COORD3D\n"
            f"*DISTRIBUTION, NAME={unique('FIBRES_D')}, LOCATION=ELEMENT, TABLE=FIBRE_TABLE\n"
        )
    else:
        fh.write(f"*DISTRIBUTION, NAME={unique('FIBRES_D')}\n")
    fh.write(", 1, 0, 0, 0, 1, 0\n")  # the default line, for elements not listed
    for text in format_rows("%d, %.9f, %.9f, %.9f, %.9f, %.9f, %.9f\n", np.column_stack([elems + 1, a, b])):
        fh.write(text)
    fh.write(
        f"*ORIENTATION, NAME={unique('FIBRES')}"
        + (", DEFINITION=COORDINATES" if flavour == "abaqus" else "")
        + "\nFIBRES_D\n"
    )


def _write_interfaces(fh, interfaces, asm, fixed, mats, model, unique):
    """Surfaces, contact pairs and ties; returns the number of contact pairs."""
    held = np.zeros(len(asm.nodes), dtype=bool)
    held[fixed] = True
    role_of = {p.name: p.role for p in asm.parts}
    contacts = 0
    for face, primary, secondary in interfaces:
        base = _name("IF", face.name)
        master = unique(base + "_S")
        fh.write(f"*SURFACE, NAME={master}, TYPE=ELEMENT\n")
        for text in format_rows("%d, S%d\n", np.column_stack([secondary[1] + 1, CCX_FACE[secondary[2]]])):
            fh.write(text)
        if face.kind == "tied":
            slaves = np.unique(primary[0])
            slaves = slaves[~held[slaves]]
            if not len(slaves):
                continue
            held[slaves] = True  # a node can be the slave of one tie only
            slave = unique(base + "_P")
            fh.write(f"*NSET, NSET={unique(base + '_PN')}\n" + _id_lines(slaves))
            fh.write(f"*SURFACE, NAME={slave}, TYPE=NODE\n{base}_PN\n")
            reach = 1.1 * face.max_gap_mm + 0.1
            fh.write(
                f"*TIE, NAME={unique(base + '_TIE')}, POSITION TOLERANCE={reach:.6g}, ADJUST=NO\n{slave}, {master}\n"
            )
            continue
        slave = unique(base + "_P")
        fh.write(f"*SURFACE, NAME={slave}, TYPE=ELEMENT\n")
        for text in format_rows("%d, S%d\n", np.column_stack([primary[1] + 1, CCX_FACE[primary[2]]])):
            fh.write(text)
        soft = [mats[role_of[p]].E for p in (face.primary.part, face.secondary.part) if role_of[p] != "bone"]
        p0 = asm.nodes[primary[0]]
        edge = float(np.median(np.linalg.norm(p0[:, 1] - p0[:, 0], axis=1)))
        slope = CONTACT_PENALTY * min(soft) / max(edge, 1e-6)
        interaction = unique(base + "_INT")
        fh.write(
            f"*SURFACE INTERACTION, NAME={interaction}\n*SURFACE BEHAVIOR, PRESSURE-OVERCLOSURE=LINEAR\n"
            f"{slope:.6g}, {0.25 * slope:.6g}\n"
        )
        fh.write(f"*CONTACT PAIR, INTERACTION={interaction}, TYPE=SURFACE TO SURFACE\n{slave}, {master}\n")
        contacts += 1
    return contacts
