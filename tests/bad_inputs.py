"""The bad-input corpus (issue 8): one function per defect, each returning the object(s) it needs
and what a batch run must say about it; ``main()`` writes the corpus as a ``sinew-dataset/1``
folder to feed to ``./sinew run`` (and to extend: add a function to CASES).

    python tests/bad_inputs.py OUT_DIR [--real ../shared/data/du_visible_human_female_left_leg]

Every case is built around the origin from small icospheres (fast to mesh) and moved to its own
slot along x by :func:`corpus`, so cases never overlap each other. Expectations (``Case.outcome``):

- ``"ok"``: a valid result (closed, oriented surface, positive tets), nothing to repair;
- ``"repaired"``: a valid result, and the report of ``Case.stage`` says what was repaired
  (:func:`repairs`: the sum of its ``Case.repaired`` counts is positive);
- ``"fails"``: the object is marked failed with one line naming it, ``Case.stage`` and a cause
  matching the regex ``Case.cause``;
- ``"warns"``: a valid result with a warning of ``Case.stage`` matching ``Case.cause``.
"""

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SLOT_MM = 150.0  # distance between the cases' centres along x


@dataclass
class Case:
    name: str
    role: str
    vertices: np.ndarray
    faces: object  # (m, 3) int array, or a list of polygons (OBJ n-gons)
    outcome: str  # "ok" | "repaired" | "fails" | "warns"
    stage: str = None  # the stage that repairs, warns or fails
    cause: str = None  # regex the failure / warning line must match
    repaired: tuple = ()  # keys of ``stage``'s record (or its "degenerate") counting repairs
    fmt: str = "ply"
    attachments: list = field(default_factory=list)  # [{"bone": name, "vertices": [...]}]
    tendons: list = field(default_factory=list)  # [[vertex, ...]]
    missing_tendon: str = None
    companions: list = field(default_factory=list)  # helper objects of the case (expected "ok")

    def objects(self):
        return [self] + [c for comp in self.companions for c in comp.objects()]

    def entry(self):
        """The manifest entry (FORMAT.md) of this object."""
        out = {"name": self.name, "role": self.role, "surface": f"{self.name}.{self.fmt}"}
        if self.attachments:
            out["attachments"] = self.attachments
        if self.tendons:
            out["tendons"] = [{"vertices": list(map(int, t))} for t in self.tendons]
        if self.missing_tendon:
            out["missing_tendon"] = {"towards": self.missing_tendon}
        return out

    def moved(self, offset):
        v = np.asarray(self.vertices, dtype=np.float64) + np.asarray(offset, dtype=np.float64)
        return Case(**{**self.__dict__, "vertices": v, "companions": [c.moved(offset) for c in self.companions]})


# --- primitives -------------------------------------------------------------------------------


def icosphere(radius=10.0, subdivisions=2, centre=(0.0, 0.0, 0.0)):
    """Closed outward-oriented icosphere: 20 * 4**subdivisions triangles."""
    t = (1.0 + 5**0.5) / 2.0
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        dtype=np.float64,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ],
        dtype=np.int64,
    )
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # midpoints of edges (ab, bc, ca) of each face
        v = np.vstack([v, v[uniq].mean(axis=1)])
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.concatenate([np.stack(x, axis=1) for x in ([a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca])])
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * radius + np.asarray(centre, dtype=np.float64)
    return v, f


def box_with_quads(size=20.0, cells=3):
    """A closed box surface of quads, plus one pentagon per side face made by splitting an edge."""
    n = cells
    g = np.linspace(-size / 2, size / 2, n + 1)
    verts, index = [], {}

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    polys = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u, w = [a for a in range(3) if a != axis]
            for i in range(n):
                for j in range(n):
                    corners = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = np.zeros(3)
                        p[axis], p[u], p[w] = sign * size / 2, g[i + di], g[j + dj]
                        corners.append(p)
                    quad = [vid(p) for p in corners]
                    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
                    if normal[axis] * sign < 0:
                        quad = quad[::-1]
                    polys.append(quad)
    return np.array(verts), polys


def _translate(vf, offset):
    v, f = vf
    return v + np.asarray(offset, dtype=np.float64), f


# --- the cases ----------------------------------------------------------------------------------


def control_bone():
    v, f = icosphere(18.0, 2)
    return Case("control_bone", "bone", v, f, "ok")


def control_muscle():
    """A healthy muscle touching the control bone, attached to it: it and its bone must finish."""
    v, f = icosphere(12.0, 2, centre=(0.0, 0.0, 32.0))
    near = np.flatnonzero(v[:, 2] < 24.0)
    return Case(
        "control_muscle",
        "muscle",
        v,
        f,
        "ok",
        attachments=[{"bone": "control_bone", "vertices": near.tolist()}],
        companions=[control_bone()],
    )


def empty_mesh():
    return Case(
        "empty_mesh",
        "muscle",
        np.zeros((0, 3)),
        np.zeros((0, 3), dtype=np.int64),
        "fails",
        stage="import",
        cause=r"no faces",
    )


def one_triangle():
    v = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    return Case(
        "one_triangle",
        "muscle",
        v,
        np.array([[0, 1, 2]]),
        "fails",
        stage="self_intersections",
        cause=r"encloses no volume",
    )


def open_with_holes():
    v, f = icosphere(12.0, 2)
    centroids = v[f].mean(axis=1)
    keep = ~((centroids[:, 2] > 10.5) | (centroids[:, 0] > 10.5))  # two holes: top cap, one side
    return Case(
        "open_with_holes", "muscle", v, f[keep], "repaired", stage="self_intersections", repaired=("holes_closed",)
    )


def nonmanifold_edge():
    """A fin: a third face on one edge of a closed sphere (split off, capped onto itself, dropped)."""
    v, f = icosphere(12.0, 2)
    a, b = f[0, 0], f[0, 1]
    tip = len(v)
    v = np.vstack([v, (v[a] + v[b]) / 2 * 1.5])
    return Case(
        "nonmanifold_edge",
        "muscle",
        v,
        np.vstack([f, [[a, b, tip]]]),
        "repaired",
        stage="self_intersections",
        repaired=("nonmanifold_edges",),
    )


def inconsistent_winding():
    v, f = icosphere(12.0, 2)
    f = f.copy()
    flip = np.flatnonzero(v[f].mean(axis=1)[:, 2] > 6.0)  # a cap of faces wound the wrong way
    f[flip] = f[flip][:, ::-1]
    return Case(
        "inconsistent_winding", "muscle", v, f, "repaired", stage="self_intersections", repaired=("faces_reoriented",)
    )


def inverted_normals():
    v, f = icosphere(12.0, 2)
    return Case(
        "inverted_normals",
        "muscle",
        v,
        f[:, ::-1].copy(),
        "repaired",
        stage="self_intersections",
        repaired=("faces_reoriented",),
    )


def duplicated_faces_and_slivers():
    """Like phalanges_metatarsals_l: zero-area two-triangle sliver components (one triangle twice,
    opposite ways) beside the main shell."""
    v, f = icosphere(12.0, 2)
    extra_v, extra_f = [], []
    for k in range(3):
        base = len(v) + 3 * k
        extra_v.append(np.array([[20.0 + k, 0, 0], [21.0 + k, 0.5, 0], [22.0 + k, 1.0, 0]]))  # collinear
        extra_f.append(np.array([[base, base + 1, base + 2], [base, base + 2, base + 1]]))
    return Case(
        "duplicated_faces_and_slivers",
        "bone",
        np.vstack([v] + extra_v),
        np.vstack([f] + extra_f),
        "repaired",
        stage="self_intersections",
        repaired=("opposite_faces_removed", "sliver_faces_removed"),
    )


def nan_coordinates():
    v, f = icosphere(12.0, 2)
    v = v.copy()
    v[5, 1] = np.nan
    v[9, 0] = np.inf
    return Case("nan_coordinates", "muscle", v, f, "fails", stage="import", cause=r"2 vertices have NaN or infinite")


def quads_and_ngons():
    v, polys = box_with_quads()
    # turn one quad into a pentagon by adding a vertex on the middle of its first edge
    a, b = polys[0][0], polys[0][1]
    v = np.vstack([v, (v[a] + v[b]) / 2])
    polys[0] = [a, len(v) - 1] + polys[0][1:]
    return Case(
        "quads_and_ngons",
        "muscle",
        v,
        polys,
        "fails",
        stage="import",
        cause=r"not a triangle mesh \(faces with \[4, 5\] vertices\)",
        fmt="obj",
    )


def loose_vertices():
    v, f = icosphere(12.0, 2)
    loose = np.array([[30.0, 0, 0], [0, 30.0, 0], [5.0, 5.0, 5.0]])  # outside and inside the shell
    return Case("loose_vertices", "muscle", np.vstack([v, loose]), f, "ok")


def disjoint_shells():
    a = icosphere(8.0, 2, centre=(0.0, -15.0, 0.0))
    b = icosphere(8.0, 2, centre=(0.0, 15.0, 0.0))
    return Case("disjoint_shells", "muscle", np.vstack([a[0], b[0]]), np.vstack([a[1], b[1] + len(a[0])]), "ok")


def muscle_inside_bone():
    bone_v, bone_f = icosphere(20.0, 2)
    v, f = icosphere(6.0, 2, centre=(2.0, 0.0, 0.0))
    return Case(
        "muscle_inside_bone",
        "muscle",
        v,
        f,
        "fails",
        stage="overlaps",
        cause=r"removed completely",
        companions=[Case("bone_around_muscle", "bone", bone_v, bone_f, "ok")],
    )


def muscle_removed_by_offset():
    """Not inside the bone, but inside the bone grown by the overlap offset (1 mm)."""
    bone_v, bone_f = icosphere(12.0, 2)
    v, f = icosphere(12.5, 2)
    v = v + 0.01 * np.sin(v)  # not the same vertex positions as the bone
    return Case(
        "muscle_removed_by_offset",
        "muscle",
        v,
        f,
        "fails",
        stage="overlaps",
        cause=r"removed completely",
        companions=[Case("bone_just_inside", "bone", bone_v, bone_f, "ok")],
    )


def attachment_out_of_range():
    v, f = icosphere(10.0, 2)
    return Case(
        "attachment_out_of_range",
        "muscle",
        v,
        f,
        "fails",
        stage="import",
        cause=r"attachment to 'control_bone': 2 vertex indices out of range 0\.\.161",
        attachments=[{"bone": "control_bone", "vertices": [0, 1, 162, 5000]}],
    )


def attachment_empty():
    v, f = icosphere(10.0, 2)
    return Case(
        "attachment_empty",
        "muscle",
        v,
        f,
        "fails",
        stage="import",
        cause=r"attachment to 'control_bone' has no vertices",
        attachments=[{"bone": "control_bone", "vertices": []}],
    )


def tendon_target_missing():
    v, f = icosphere(10.0, 2)
    return Case(
        "tendon_target_missing",
        "muscle",
        v,
        f,
        "fails",
        stage="tendon",
        cause=r"'no_such_bone' is not in the scene",
        missing_tendon="no_such_bone",
    )


def tendon_target_above():
    """The 'foot' bone lies above the muscle: no tendon can grow down to it."""
    bone_v, bone_f = icosphere(8.0, 2, centre=(0.0, 0.0, 60.0))
    v, f = icosphere(10.0, 2)
    return Case(
        "tendon_target_above",
        "muscle",
        v,
        f,
        "warns",
        stage="tendon",
        cause=r"lies above the muscle",
        missing_tendon="bone_above",
        companions=[Case("bone_above", "bone", bone_v, bone_f, "ok")],
    )


CASES = (
    control_muscle,
    empty_mesh,
    one_triangle,
    open_with_holes,
    nonmanifold_edge,
    inconsistent_winding,
    inverted_normals,
    duplicated_faces_and_slivers,
    nan_coordinates,
    quads_and_ngons,
    loose_vertices,
    disjoint_shells,
    muscle_inside_bone,
    muscle_removed_by_offset,
    attachment_out_of_range,
    attachment_empty,
    tendon_target_missing,
    tendon_target_above,
)

#: real surfaces with known defects (README of the data): zero-area slivers, duplicated faces
REAL_CASES = {"phalanges_metatarsals_l": "bone", "cartilage_talus_l": "cartilage"}


def corpus(cases=CASES):
    """``[Case]`` with every case (and its companions) moved to its own slot along x."""
    return [make().moved((SLOT_MM * i, 0.0, 0.0)) for i, make in enumerate(cases)]


# --- writing ----------------------------------------------------------------------------------


def write_surface(path, vertices, faces):
    """PLY (through core's writer, any vertex count incl. NaN) or OBJ (polygons of any size)."""
    path = Path(path)
    if path.suffix == ".obj":
        lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, dtype=np.float64).tolist()]
        lines += ["f " + " ".join(str(i + 1) for i in poly) for poly in faces]
        path.write_text("\n".join(lines) + "\n")
        return
    from core.surface_io import write_ply

    write_ply(path, vertices, np.asarray(faces, dtype=np.int64).reshape(-1, 3))


def write_corpus(out_dir, cases=None, *, name="bad_inputs", real_data=None):
    """Write every case's surfaces and one manifest ``<out_dir>/<name>.json``; returns its path.

    ``real_data``: the folder of the real surfaces; their defective files (REAL_CASES) are
    referenced by relative path, not copied."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    objects = [obj for case in (cases if cases is not None else corpus()) for obj in case.objects()]
    entries = []
    for obj in objects:
        write_surface(out / f"{obj.name}.{obj.fmt}", obj.vertices, obj.faces)
        entries.append(obj.entry())
    if real_data is not None:
        import os

        for real, role in REAL_CASES.items():
            rel = os.path.relpath(Path(real_data).resolve() / f"{real}.ply", out.resolve())
            entries.append({"name": real, "role": role, "surface": rel})
    manifest = out / f"{name}.json"
    manifest.write_text(
        json.dumps(
            {"format": "sinew-dataset/1", "name": name, "units": "mm", "superior": "+z", "objects": entries}, indent=1
        )
    )
    return manifest


def repairs(case, record):
    """How many repairs ``record`` (the report of ``case.stage``) counts under ``case.repaired``.

    (Blender's mesh validation drops one face of each opposite pair, so the same sliver shows up
    as an opposite pair in core and as an open zero-area component in Blender.)"""
    nested = {**record.get("degenerate", {}), **record.get("repair", {})}
    return sum(int(record.get(key, nested.get(key, 0)) or 0) for key in case.repaired)


def expectations(cases=None):
    """``{object name: Case}`` of every object of the corpus, companions included."""
    return {obj.name: obj for case in (cases if cases is not None else corpus()) for obj in case.objects()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", help="folder to write the corpus into")
    parser.add_argument("--real", help="folder of the real surfaces, to add their defective files")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for core
    manifest = write_corpus(args.out, real_data=args.real)
    for obj in expectations().values():
        print(f"{obj.name:32s} {obj.outcome:9s} {obj.stage or '':20s} {obj.cause or ','.join(obj.repaired)}")
    print(f"wrote {manifest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
