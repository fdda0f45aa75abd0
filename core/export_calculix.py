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

Names: CalculiX upper-cases names and allows 80 characters; part ``soleus_l`` gives element
sets ``SOLEUS_L`` (all), ``SOLEUS_L_BODY``, ``SOLEUS_L_TENDON`` and node sets ``SOLEUS_L_N``,
``SOLEUS_L_ATTACH_TIBIA_L``, ``SOLEUS_L_TENDON_N``. Data lines stay under 132 characters.
"""
from pathlib import Path

import numpy as np

from .errors import SinewError
from .fe_model import (ATTACHMENT, STAGE, TENDON, ExportResult, format_rows, id_lines,
                       prepare_solver_model, safe_name, solver_notes, summarize)
from .atomic import atomic_write

MAX_NAME = 80
SOLVERS = ("ITERATIVE CHOLESKY", "SPOOLES", "PARDISO", "ITERATIVE SCALING")
FLAVOURS = ("calculix", "abaqus")
IDS_PER_LINE = 10  # 10 ids of up to 10 digits plus ", " stay under ccx's 132-character lines


def _name(*pieces):
    name = "_".join(safe_name(p) for p in pieces).upper()
    if len(name) > MAX_NAME:
        raise SinewError(f"CalculiX name {name!r} is longer than {MAX_NAME} characters", stage=STAGE)
    return name


def _id_lines(ids):
    """1-based ids, IDS_PER_LINE per line."""
    return "".join(line + "\n" for line in id_lines(np.asarray(ids) + 1, IDS_PER_LINE, ", "))


def write_inp(path, model, *, flavour="calculix", solver=None):
    """Write ``model`` to ``path`` (.inp); return an ExportResult of what was written.

    ``flavour`` is ``"calculix"`` or ``"abaqus"`` (see the module docstring). ``solver`` is
    CalculiX's *STATIC equation solver, ``"ITERATIVE CHOLESKY"`` when not given. The default
    preconditioned conjugate gradient
    needs a fraction of a direct solver's memory and time on these models (144k tets with
    tendon elements 10^4 times stiffer than muscle: 3.5 s / 130 MB against SPOOLES's 23 s /
    1 GB, same displacements to 2e-5 mm); ``"SPOOLES"`` is the direct fallback."""
    if flavour not in FLAVOURS:
        raise SinewError(f"unknown .inp flavour {flavour!r} (one of {', '.join(FLAVOURS)})", stage=STAGE)
    if flavour == "abaqus" and solver is not None:
        raise SinewError(f"solver {solver!r} is a CalculiX choice; the abaqus flavour uses Abaqus's default",
                         stage=STAGE)
    if flavour == "calculix":
        solver = solver or "ITERATIVE CHOLESKY"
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

    sections, soft_elements, fixed_nodes = [], [], []
    with atomic_write(path, "w") as fh:
        fh.write(f"** Sinew export of {safe_name(model.name)}: units mm, N, MPa, tonne/mm^3, s\n")
        fh.write("** bones and attachment nodes fixed; soft tissue linear elastic; gravity step\n")
        for name, why in left_out.items():
            fh.write(f"** left out of the solve, unconstrained: {safe_name(name)} ({why})\n")
        fh.write(f"*HEADING\nSinew model {safe_name(model.name)}\n")
        fh.write("*NODE\n")
        for text in format_rows("%d, %.12g, %.12g, %.12g\n",
                                np.column_stack([np.arange(1, len(asm.nodes) + 1), asm.nodes])):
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
                sections.append((elset, role))
                if p.soft:
                    soft_elements.append(elems)
            fh.write(f"*ELSET, ELSET={base}\n" + _id_lines(np.concatenate([g[1] for g in groups])))

            nset = unique(_name(p.name, "N"))
            lo, hi = asm.node_start[i], asm.node_start[i + 1]
            fh.write(f"*NSET, NSET={nset}, GENERATE\n{lo + 1}, {hi}, 1\n")
            if p.role == "bone":
                fixed_nodes.append(np.arange(lo, hi))
            for key, ids in asm.node_sets[i].items():
                if not len(ids):
                    continue
                if key.startswith(ATTACHMENT):
                    set_name = unique(_name(p.name, "ATTACH", key[len(ATTACHMENT):]))
                    if p.soft:
                        fixed_nodes.append(np.asarray(ids))
                elif key == TENDON:
                    set_name = unique(_name(p.name, "TENDON", "N"))
                else:
                    set_name = unique(_name(p.name, key))
                fh.write(f"*NSET, NSET={set_name}\n" + _id_lines(ids))

        for role in sorted({r for _, r in sections}):
            m = mats[role]
            fh.write(f"*MATERIAL, NAME={_name(role)}\n*ELASTIC\n{m.E:.12g}, {m.v:.12g}\n"
                     f"*DENSITY\n{m.density:.12g}\n")
        for elset, role in sections:
            fh.write(f"*SOLID SECTION, ELSET={elset}, MATERIAL={_name(role)}\n")

        if soft_elements:
            fh.write(f"*ELSET, ELSET={unique('SOFT_TISSUE')}\n" + _id_lines(np.concatenate(soft_elements)))
        if fixed_nodes:
            fh.write(f"*NSET, NSET={unique('FIXED')}\n" + _id_lines(np.unique(np.concatenate(fixed_nodes))))
            fh.write("*BOUNDARY\nFIXED, 1, 3\n")

        fh.write("*STEP\n*STATIC" + (f", SOLVER={solver}\n" if flavour == "calculix" else "\n"))
        if soft_elements and g_mag > 0:
            d = g / g_mag
            fh.write(f"*DLOAD\nSOFT_TISSUE, GRAV, {g_mag:.12g}, {d[0]:.12g}, {d[1]:.12g}, {d[2]:.12g}\n")
        fh.write("*NODE FILE\nU\n*EL FILE\nS\n*END STEP\n")

    return ExportResult("calculix", str(Path(path)), int(len(asm.nodes)), int(len(asm.elements)),
                        summarize(asm), left_out,
                        notes=["bones and attachment nodes fixed (*BOUNDARY 1-3)",
                               "soft tissue linear elastic (neo-Hookean small-strain E, v)",
                               f"{flavour} flavour" + (f", equation solver {solver}" if solver else "")]
                     + solver_notes(asm))
