"""Every pipeline stage, headless on the core functions, on real anatomy: time and peak memory.

    python bench/bench_pipeline.py [--quick] [--skip-leg] [--skip-leg-tetmesh] [--skip-batch] [--workers 2]

Inputs: the ``vhf_lower_leg_l`` manifest (11 objects, attachments, 3 missing tendons) and the
whole real left leg (every PLY in the data folder, roles from the file names, no attachments;
``cartilage_talus_l`` is left out: a 40k-triangle shell enclosing 18 mm^3, see the data README).
The whole leg goes through every stage, tet meshing with CGAL (62 objects, ~20 s since bones stop their
sliver perturbation at 5 degrees; ``--skip-leg-tetmesh`` stops before it).
Each stage runs in a fresh process on the previous stage's output, so its peak RSS is its own
(interpreter and libraries included: the baseline row); headless end to end is the sum of the
stage times and the largest stage peak. Tet meshing here is sequential on one core; the
end-to-end ``./sinew run ... --workers N`` row is the real batch (Blender, N worker processes),
timed with its whole process tree's memory. ``--quick``: three objects of the manifest, fewer
smoothing steps, coarse tets, no whole leg, no batch run.

Issue 7's goal: vhf_lower_leg_l end to end under 2 minutes on 2 cores, peak memory under 4 GB.
"""

import math
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    DATA,
    ROOT,
    SCENES,
    baseline_rss_mb,
    measure,
    parse_args,
    print_table,  # noqa: E402
    run_command,
)

from core import hulls as core_hulls  # noqa: E402
from core import parameters  # noqa: E402
from core.errors import SinewError  # noqa: E402

MANIFEST = SCENES / "vhf_lower_leg_l.json"
GOAL_SECONDS = 120.0
GOAL_MB = 4096.0
STAGES = ("smooth", "hulls", "tendon", "self_intersections", "overlaps", "tetmesh", "export")
BONES = (
    "tibia",
    "fibula",
    "talus",
    "calcaneus",
    "patella",
    "cuboid",
    "navicular",
    "cuneiform",
    "phalanges_metatarsals",
    "sacrum",
    "coccyx",
)
# --quick: one muscle with an attachment, one with a missing tendon, its bone; fewer smoothing
# steps and coarse muscle tets
QUICK_OBJECTS = ("popliteus_l", "gastrocnemius_lateral_head_l", "calcaneus_l")
QUICK_PARAMS = {
    "smooth_iterations": 100,
    "muscle_facet_size": 10.0,
    "muscle_facet_distance": 1.5,
    "muscle_cell_size": 10.0,
}
BROKEN = {"cartilage_talus_l": "40k triangles enclosing 18 mm^3 (data README)"}


def role_from_name(stem):
    if stem.startswith("cartilage_"):
        return "cartilage"
    if stem.startswith("ligament_"):
        return "ligament"
    return "bone" if any(b in stem for b in BONES) else "muscle"


# --- the pipeline state: plain dicts, pickled between stage processes ---------------------------


def state_from_dataset(ds):
    objects = {}
    for o in ds.objects:
        objects[o.name] = {
            "role": o.role,
            "v": o.vertices,
            "f": o.faces,
            "attachments": [(a.bone, a.vertices) for a in o.attachments],
            "tendons": list(o.tendons),
            "missing_tendon": o.missing_tendon,
        }
    return {
        "name": ds.name,
        "superior": np.asarray(ds.superior, float),
        "objects": objects,
        "hulls": {},
        "tets": {},
        "failed": dict(ds.problems),
        "params": parameters.defaults(),
    }


def load_state(source):
    """``source``: 'quick', 'lower_leg' or 'leg'."""
    if source in ("quick", "lower_leg"):
        from core.dataset import load_manifest

        ds = load_manifest(MANIFEST)
        if source == "lower_leg":
            return state_from_dataset(ds)
        ds.objects = [o for o in ds.objects if o.name in QUICK_OBJECTS]
        state = state_from_dataset(ds)
        state["params"].update(QUICK_PARAMS)
        return state
    from core.dataset import Dataset, SurfaceObject
    from core.surface_io import read_surface

    objs = []
    for path in sorted(DATA.glob("*.ply")):
        if path.stem in BROKEN:
            continue
        v, f = read_surface(path)
        objs.append(SurfaceObject(path.stem, role_from_name(path.stem), v, f))
    ds = Dataset(
        "du_visible_human_female_left_leg",
        np.array([0.0, 0.0, 1.0]),
        objs,
        {n: f"object {n!r}: skipped, {why}" for n, why in BROKEN.items()},
    )
    return state_from_dataset(ds)


def _per_object(state, stage, fn, names=None):
    for name in list(names if names is not None else state["objects"]):
        try:
            fn(name, state["objects"][name])
        except SinewError as err:
            state["failed"][name] = str(err.with_context(obj=name, stage=stage))
            del state["objects"][name]


def stage_smooth(state):
    p = state["params"]
    from core.smooth import taubin_smooth

    def one(name, o):
        o["v"], _ = taubin_smooth(
            o["v"], o["f"], lam=p["smooth_lambda"], mu=p["smooth_mu"], iterations=p["smooth_iterations"]
        )

    _per_object(state, "smooth", one)


def stage_hulls(state):
    grow = state["params"]["hull_grow"]

    def one(name, o):
        hulls = {}
        for bone, idx in o["attachments"]:
            hulls.setdefault(f"attachment:{bone}", []).append(core_hulls.region_hull(o["v"], idx, grow=grow))
        for idx in o["tendons"]:
            hulls.setdefault("tendon", []).append(core_hulls.region_hull(o["v"], idx, grow=grow))
        if hulls:
            state["hulls"][name] = hulls

    _per_object(state, "hulls", one)


def stage_tendon(state):
    from core import tendons

    p, grow = state["params"], state["params"]["hull_grow"]

    def one(name, o):
        bone = state["objects"].get(o["missing_tendon"])
        if bone is None:
            raise SinewError(f"tendon target {o['missing_tendon']!r} is not in the run")
        v, f, r = tendons.generate_tendon(
            o["v"],
            o["f"],
            foot_top_height=tendons.foot_top(bone["v"], state["superior"]),
            superior=state["superior"],
            theta_deg=p["tendon_theta"],
            row_spacing=p["tendon_row_spacing"],
            smooth_iterations=p["tendon_smooth_iterations"],
            name=name,
        )
        if r.status == "generated":
            o["v"], o["f"] = v, f
            hulls = state["hulls"].setdefault(name, {})
            hulls.setdefault("tendon", []).append(core_hulls.region_hull(v, r.tendon_vertices, grow=grow))
            hulls.setdefault(f"attachment:{o['missing_tendon']}", []).append(
                core_hulls.region_hull(v, r.foot_attachment_vertices, grow=grow)
            )

    _per_object(state, "tendon", one, [n for n, o in state["objects"].items() if o["missing_tendon"]])


def stage_self_intersections(state):
    p = state["params"]
    from core.self_intersections import remove_self_intersections

    def one(name, o):
        o["v"], o["f"], _ = remove_self_intersections(
            o["v"], o["f"], min_edge=p["degenerate_min_edge"], min_angle_deg=p["degenerate_min_angle"], name=name
        )

    _per_object(state, "self_intersections", one)


def stage_overlaps(state):
    from core.overlaps import remove_overlaps

    objs = state["objects"]
    new, result = remove_overlaps(
        {n: (o["v"], o["f"]) for n, o in objs.items()},
        {n: o["role"] for n, o in objs.items()},
        offset=state["params"]["overlap_offset"],
    )
    for name, record in result.objects.items():
        if record.status in ("removed", "failed"):
            state["failed"][name] = f"object {name!r}, stage overlaps: {record.status} {record.error or ''}"
            del objs[name]
        elif name in new:
            objs[name]["v"], objs[name]["f"] = new[name]


def stage_tetmesh(state):
    from core import tetmesh

    p = state["params"]

    def one(name, o):
        sizing = tetmesh.sizing_from_parameters(o["role"], p)
        nodes, tets, r = tetmesh.tetrahedralize(o["v"], o["f"], sizing=sizing, backend=p["tet_backend"], name=name)
        state["tets"][name] = (nodes, tets, r.backend, r.seconds)

    _per_object(state, "tetmesh", one)


def stage_export(state):
    from core.export_calculix import write_inp
    from core.export_febio import write_feb
    from core.export_vtu import write_vtu
    from core.fe_model import FEModel, Part

    parts = []
    for name, (nodes, tets, _, _) in state["tets"].items():
        hulls = state["hulls"].get(name)
        sets = core_hulls.node_sets(nodes, hulls) if hulls else {}
        parts.append(Part(name, state["objects"][name]["role"], nodes, tets, node_sets=sets))
    model, _ = FEModel.with_superior(state["name"], parts, state["superior"]).without_missing_bones()
    with tempfile.TemporaryDirectory(prefix="sinew_bench_export_") as out:
        for ext, writer in (("feb", write_feb), ("inp", write_inp), ("vtu", write_vtu)):
            writer(Path(out) / f"{state['name']}.{ext}", model)


STAGE_FUNCTIONS = {s: globals()[f"stage_{s}"] for s in STAGES}


def summary(state):
    objs = state["objects"]
    tets = state["tets"]
    return {
        "objects": len(objs),
        "triangles": int(sum(len(o["f"]) for o in objs.values())),
        "tets": int(sum(len(t[1]) for t in tets.values())),
        "tetwild": sorted(n for n, t in tets.items() if t[2] == "tetwild"),
        "slowest": sorted(((t[3], n, t[2]) for n, t in tets.items()), reverse=True)[:3],
        "failed": dict(state["failed"]),
    }


# --- run in fresh processes ---------------------------------------------------------------------


def prepare(source, dst, tet_backend=None):
    state = load_state(source)
    if tet_backend:
        state["params"]["tet_backend"] = tet_backend
    with open(dst, "wb") as fh:
        pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return summary(state)


def run_stage(stage, src, dst):
    """One stage on the state in ``src``; the new state goes to ``dst``. Returns (seconds, summary)
    where seconds is the stage alone, without reading and writing the state."""
    with open(src, "rb") as fh:
        state = pickle.load(fh)
    t = time.perf_counter()
    STAGE_FUNCTIONS[stage](state)
    seconds = time.perf_counter() - t
    with open(dst, "wb") as fh:
        pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return seconds, summary(state)


def bench_dataset(source, label, timeout, tet_backend=None, stages=STAGES):
    rows, failed = [], {}
    with tempfile.TemporaryDirectory(prefix="sinew_bench_pipeline_") as tmp:
        src = os.path.join(tmp, "state0.pkl")
        m = measure(prepare, source=source, dst=src, tet_backend=tet_backend, timeout=timeout)
        if m.error:
            print(f"{label}: could not load: {m.error}")
            return None
        info = m.result
        rows.append(["load", m.seconds, m.peak_rss_mb, info["objects"], info["triangles"], ""])
        for i, stage in enumerate(stages):
            dst = os.path.join(tmp, f"state{i + 1}.pkl")
            m = measure(run_stage, stage=stage, src=src, dst=dst, timeout=timeout)
            if m.error:
                rows.append([stage, math.nan, m.peak_rss_mb, "-", "-", m.error[:60]])
                break
            seconds, info = m.result
            note = f"{info['tets']} tets" if stage == "tetmesh" else ""
            if stage == "tetmesh":
                note += "; slowest " + ", ".join(f"{n} {t:.0f} s ({b})" for t, n, b in info["slowest"])
            rows.append([stage, seconds, m.peak_rss_mb, info["objects"], info["triangles"], note])
            failed = info["failed"]
            os.remove(src)
            src = dst
    stage_rows = [r for r in rows[1:] if not math.isnan(r[1])]
    e2e = (sum(r[1] for r in stage_rows), max(r[2] for r in stage_rows)) if len(stage_rows) == len(stages) else None
    if e2e:
        rows.append(["end to end (sum of stages, max RSS)", e2e[0], e2e[1], rows[-1][3], rows[-1][4], ""])
    print_table(
        ["stage", "time s", "peak RSS MB", "objects", "triangles", "note"],
        rows,
        title=f"{label}: each stage in a fresh process (headless core)",
    )
    for why in failed.values():
        print(f"  failed/skipped: {why}")
    return e2e


def bench_batch(workers, timeout):
    with tempfile.TemporaryDirectory(prefix="sinew_bench_batch_") as out:
        run = run_command(
            [ROOT / "sinew", "run", MANIFEST, "--out", out, "--force", "--workers", str(workers)],
            cwd=ROOT,
            timeout=timeout,
        )
    stage_times = [line for line in run.output.splitlines() if " done, " in line]
    print(f"\n./sinew run vhf_lower_leg_l.json --workers {workers}: exit {run.returncode}")
    for line in stage_times:
        print("  " + line.strip())
    if run.returncode != 0:
        print("  last lines:\n    " + "\n    ".join(run.output.strip().splitlines()[-5:]))
    return run


def main():
    args = parse_args(
        __doc__,
        lambda ap: (
            ap.add_argument("--skip-leg", action="store_true", help="not the whole left leg"),
            ap.add_argument("--skip-batch", action="store_true", help="not the real ./sinew run"),
            ap.add_argument("--workers", type=int, default=2),
            ap.add_argument(
                "--skip-leg-tetmesh", action="store_true", help="stop the whole leg before tet meshing (and export)"
            ),
            ap.add_argument(
                "--leg-tet-backend",
                default="gmsh",
                choices=("auto", "gmsh", "cgal", "tetwild"),
                help="whole leg: 'gmsh' keeps the run bounded (objects it refuses fail with the "
                "reason); 'auto' sends them to fTetWild, minutes each",
            ),
            ap.add_argument("--timeout", type=float, default=900.0),
        ),
    )
    print(f"baseline (interpreter + numpy/scipy/manifold3d/core imported): {baseline_rss_mb():.0f} MB RSS")
    if args.quick:
        bench_dataset("quick", f"--quick: {', '.join(QUICK_OBJECTS)}, {QUICK_PARAMS}", args.timeout)
        return
    e2e = bench_dataset("lower_leg", "vhf_lower_leg_l", args.timeout)
    if not args.skip_leg:
        leg_stages = STAGES[: STAGES.index("tetmesh")] if args.skip_leg_tetmesh else STAGES
        bench_dataset(
            "leg",
            f"whole left leg (62 objects{', without tet meshing' if args.skip_leg_tetmesh else ''})",
            args.timeout,
            tet_backend=args.leg_tet_backend,
            stages=leg_stages,
        )
    rows = []
    if e2e:
        rows.append(["headless core, 1 core (sum of stages)", e2e[0], e2e[1], "-"])
    if not args.skip_batch:
        run = bench_batch(args.workers, args.timeout)
        rows.append([f"./sinew run --workers {args.workers}", run.seconds, run.tree_peak_mb, run.process_peak_mb])
    print_table(
        ["vhf_lower_leg_l end to end", "time s", "peak RSS MB (tree)", "largest process MB"],
        rows,
        title=f"goal: < {GOAL_SECONDS:.0f} s on 2 cores, < {GOAL_MB:.0f} MB",
    )
    for name, seconds, mb, _ in rows:
        ok_t, ok_m = seconds < GOAL_SECONDS, mb < GOAL_MB
        print(
            f"  {name}: time {'PASS' if ok_t else 'FAIL'} ({seconds:.0f} s), "
            f"memory {'PASS' if ok_m else 'FAIL'} ({mb:.0f} MB)"
        )
    print(f"  (machine: {os.cpu_count()} cores, shared with other work: times are noisy)")


if __name__ == "__main__":
    main()
