"""The hostile-input corpus (issue 17): bad manifests, surface files, parameter files and command
lines, each with the exact outcome a run must give. Complements ``bad_inputs.py`` (bad geometry).

    python tests/hostile_inputs.py OUT_DIR     # writes the corpus, prints each case and its outcome

Kinds of case:

- :data:`OBJECT_CASES`: one bad manifest entry (and the files it needs) beside healthy objects:
  that object fails at import with one line matching ``message``, the others run (exit code 1);
- :data:`NAME_CASES`: names that are not file or solver names (paths, case clashes, 300 characters):
  the object runs, under the file name ``core.dataset.output_names`` gives it;
- :data:`MANIFEST_CASES`: a manifest wrong as a whole: one line, exit code 2, nothing written;
- :data:`PARAMS_CASES`: a bad ``--params`` file: one line, exit code 2, nothing written;
- :data:`CLI_CASES`: a bad command line: one line, exit code 2, nothing written.

Every case writes its files with :func:`write` into a folder of its own; the surfaces are small
icospheres (``bad_inputs.icosphere``) so a run of the whole corpus takes seconds.
"""

import contextlib
import json
import os
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_inputs import icosphere  # noqa: E402

GOOD_BONE = "good_bone"
GOOD_MUSCLE = "good_muscle"


@dataclass
class Case:
    name: str
    message: str  # regex the one line must match
    build: object  # folder -> manifest entries (object cases) or a path / argument list
    code: int = 2  # exit code of a run with this case alone
    key: str = None  # report key of a failing object, when it is not ``name``


#: the healthy pair's spheres for a run that must still be smoothing seconds after it starts:
#: 1.3 M triangles each (14 s at 100000 iterations, one core). The filter's series makes the
#: iteration count cheap (100000: 360 products), so the size is what takes the time
SLOW_SUBDIVISIONS = 8


def sphere_ply(folder, name, radius=8.0, centre=(0.0, 0.0, 0.0), subdivisions=1):
    """A closed icosphere (small by default) as a binary PLY ``folder/name.ply``; returns the file name."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from core.surface_io import write_ply

    v, f = icosphere(radius, subdivisions, centre=centre)
    write_ply(Path(folder) / f"{name}.ply", v, f)
    return f"{name}.ply"


def healthy(folder, subdivisions=1):
    """The bone and the muscle attached to it that every object run holds: they must finish."""
    bone = sphere_ply(folder, GOOD_BONE, 12.0, subdivisions=subdivisions)
    muscle = sphere_ply(folder, GOOD_MUSCLE, 8.0, centre=(0.0, 0.0, 19.0), subdivisions=subdivisions)
    return [
        {"name": GOOD_BONE, "role": "bone", "surface": bone},
        {
            "name": GOOD_MUSCLE,
            "role": "muscle",
            "surface": muscle,
            "attachments": [{"bone": GOOD_BONE, "vertices": [0, 1, 2]}],
        },
    ]


def _ply_header(fmt, n_vertices, n_faces, vertex_type="float"):
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {n_vertices}\nproperty {vertex_type} x\n"
        f"property {vertex_type} y\nproperty {vertex_type} z\nelement face {n_faces}\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode()


def _entry(name, surface, **extra):
    return {"name": name, "role": "muscle", "surface": surface, **extra}


def _with_file(name, data, suffix=".ply", **extra):
    """An entry whose surface file holds ``data`` (bytes)."""

    def build(folder):
        (Path(folder) / f"{name}{suffix}").write_bytes(data)
        return [_entry(name, f"{name}{suffix}", **extra)]

    return build


def _with_sphere(name, **extra):
    def build(folder):
        return [_entry(name, sphere_ply(folder, name, 6.0, centre=(40.0, 0.0, 0.0)), **extra)]

    return build


def _raw(entry, surface_of=None):
    """A literal entry (anything JSON), with a sphere file for ``surface_of``."""

    def build(folder):
        if surface_of:
            sphere_ply(folder, surface_of, 6.0, centre=(40.0, 0.0, 0.0))
        return [entry]

    return build


def _sparse(name, size):
    def build(folder):
        path = Path(folder) / f"{name}.ply"
        with open(path, "wb") as fh:
            fh.write(_ply_header("binary_little_endian", 3, 1))
            fh.truncate(size)
        return [_entry(name, path.name)]

    return build


def _symlink_loop(name):
    def build(folder):
        a, b = Path(folder) / f"{name}.ply", Path(folder) / f"{name}_b.ply"
        a.symlink_to(b.name)
        b.symlink_to(a.name)
        return [_entry(name, a.name)]

    return build


def _fifo(name):
    def build(folder):
        os.mkfifo(Path(folder) / f"{name}.ply")  # reading it would wait for a writer forever
        return [_entry(name, f"{name}.ply")]

    return build


def _folder_surface(name):
    def build(folder):
        (Path(folder) / f"{name}.ply").mkdir()
        return [_entry(name, f"{name}.ply")]

    return build


def _stl_ascii(value):
    lines = ["solid s"]
    v, f = icosphere(6.0, 1)
    v = v.copy()
    v[0] = value
    for tri in f:
        lines += [
            "facet normal 0 0 0",
            "outer loop",
            *(f"vertex {x!r} {y!r} {z!r}" for x, y, z in v[tri].tolist()),
            "endloop",
            "endfacet",
        ]
    return ("\n".join(lines + ["endsolid s"]) + "\n").encode()


def _stl_binary(value):
    v, f = icosphere(6.0, 1)
    v = v.astype("<f4")
    v[0] = value
    body = b"".join(np.zeros(3, "<f4").tobytes() + v[t].tobytes() + b"\0\0" for t in f)
    return b"\0" * 80 + struct.pack("<I", len(f)) + body


def _off_sphere(folder, name):
    v, f = icosphere(6.0, 1, centre=(-40.0, 0.0, 0.0))
    text = (
        [f"OFF\n{len(v)} {len(f)} 0"]
        + [f"{x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
        + [f"3 {a} {b} {c}" for a, b, c in f]
    )
    (Path(folder) / f"{name}.off").write_text("\n".join(text) + "\n")
    return f"{name}.off"


_ASCII_LIE = _ply_header("ascii", 12, 20) + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
_TRUNCATED = _ply_header("binary_little_endian", 500, 900) + np.zeros(30, "<f4").tobytes()
_FLOAT128 = _ply_header("binary_little_endian", 3, 1, vertex_type="float128") + b"\0" * 64
_HUGE_COUNT = _ply_header("binary_little_endian", 10**30, 1)
_NEGATIVE_COUNT = _ply_header("ascii", -3, 1)

#: one bad object each; its line is ``object '<name>', stage import: <message>``
OBJECT_CASES = (
    Case(
        "ply_ascii_header_lies",
        r"the header promises 32 data lines but the file has 4",
        _with_file("ply_ascii_header_lies", _ASCII_LIE),
    ),
    Case(
        "ply_truncated_body",
        r"the header promises 6000 bytes of element 'vertex' but the file ends after 120",
        _with_file("ply_truncated_body", _TRUNCATED),
    ),
    Case("ply_float128", r"unknown PLY property type 'float128'", _with_file("ply_float128", _FLOAT128)),
    Case(
        "ply_1e30_vertices",
        r"PLY element 'vertex' count 1000000000000000000000000000000 is more than the "
        r"20000000 Sinew reads",
        _with_file("ply_1e30_vertices", _HUGE_COUNT),
    ),
    Case(
        "ply_negative_count",
        r"count '-3' is not a non-negative integer",
        _with_file("ply_negative_count", _NEGATIVE_COUNT),
    ),
    Case("ply_not_a_ply", r"is not a PLY file", _with_file("ply_not_a_ply", b"solid nothing\n")),
    Case(
        "ply_sparse_64_gib",
        r"is 64\.0 GiB, more than the 2 GiB a surface may have",
        _sparse("ply_sparse_64_gib", 64 << 30),
    ),
    Case("surface_symlink_loop", r"surface_symlink_loop\.ply is a symlink loop", _symlink_loop("surface_symlink_loop")),
    Case(
        "surface_is_a_folder",
        r"surface_is_a_folder\.ply is a folder, not a file",
        _folder_surface("surface_is_a_folder"),
    ),
    Case("surface_is_a_fifo", r"surface .*surface_is_a_fifo\.ply is not a regular file", _fifo("surface_is_a_fifo")),
    Case(
        "surface_empty_name",
        r"no surface file given",
        _raw({"name": "surface_empty_name", "role": "muscle", "surface": ""}),
    ),
    Case(
        "surface_name_with_newline",
        r"the surface file name contains control characters",
        _raw({"name": "surface_name_with_newline", "role": "muscle", "surface": "a\nb.ply"}),
    ),
    Case(
        "ply_bad_format_line",
        r"the second header line must be 'format ascii\|binary_little_endian",
        _with_file("ply_bad_format_line", b"ply\nformat binary_middle_endian 1.0\nend_header\n"),
    ),
    Case("surface_missing", r"surface file not found: .*nowhere\.ply", _raw(_entry("surface_missing", "nowhere.ply"))),
    Case(
        "surface_unsupported",
        r"unsupported surface format '\.xyz'",
        _with_file("surface_unsupported", b"0 0 0\n", suffix=".xyz"),
    ),
    Case(
        "surface_is_a_number",
        r"'surface' must be a file name, not an integer",
        _raw({"name": "surface_is_a_number", "role": "muscle", "surface": 5}),
    ),
    Case(
        "stl_binary_wrong_count",
        r"is neither a binary STL \(its header says 7 triangles",
        _with_file("stl_binary_wrong_count", b"\xff" * 80 + struct.pack("<I", 7) + b"\xff" * 100, suffix=".stl"),
    ),
    Case(
        "stl_1e30_coordinates",
        r"coordinates reach 1e\+30 mm, beyond the 1e\+06 mm",
        _with_file("stl_1e30_coordinates", _stl_binary(1e30), suffix=".stl"),
    ),
    Case(
        "stl_1e39_coordinates",
        r"coordinates reach 1e\+39 mm",
        _with_file("stl_1e39_coordinates", _stl_ascii(1e39), suffix=".stl"),
    ),
    Case(
        "all_vertices_coincide",
        r"all 4 vertices lie within 0\.001 mm of each other: the surface has no extent",
        _with_file(
            "all_vertices_coincide",
            b"v 5 5 5\nv 5 5 5\nv 5 5 5\nv 5 5 5\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n",
            suffix=".obj",
        ),
    ),
    Case(
        "obj_bad_number",
        r"cannot read obj_bad_number\.obj: ValueError",
        _with_file("obj_bad_number", b"v 0 0 0\nv 1 0 x\nv 0 1 0\nf 1 2 3\n", suffix=".obj"),
    ),
    Case(
        "off_lying_counts",
        r"the header promises 50 vertices but the file ends before them",
        _with_file("off_lying_counts", b"OFF\n50 10 0\n0 0 0\n", suffix=".off"),
    ),
    Case(
        "entry_is_a_string",
        r"each entry of 'objects' must be an object, not a string",
        _raw("just a string"),
        key="entry 3",
    ),
    Case(
        "name_is_a_number",
        r"the name must be a non-empty string; got 123",
        _raw({"name": 123, "role": "muscle", "surface": "x.ply"}),
        key="entry 3",
    ),
    Case(
        "name_with_newline",
        r"the name contains control characters",
        _raw({"name": "bad\nname", "role": "muscle", "surface": "x.ply"}),
        key="bad\nname",
    ),
    Case("unknown_entry_key", r"unknown key 'attachements'", _with_sphere("unknown_entry_key", attachements=[])),
    Case(
        "role_is_a_list",
        r"unknown role \['muscle'\]",
        _raw({"name": "role_is_a_list", "role": ["muscle"], "surface": "x.ply"}),
    ),
    Case(
        "attachments_a_dict",
        r"'attachments' must be a list of objects",
        _with_sphere("attachments_a_dict", attachments={"bone": GOOD_BONE, "vertices": [1]}),
    ),
    Case(
        "attachments_list_of_lists",
        r"'attachments' must be a list of objects",
        _with_sphere("attachments_list_of_lists", attachments=[[GOOD_BONE, [1, 2]]]),
    ),
    Case(
        "index_text",
        r"vertex indices must be integers; got 'abc' \(a string\)",
        _with_sphere("index_text", attachments=[{"bone": GOOD_BONE, "vertices": [1, "abc"]}]),
    ),
    Case(
        "index_quoted_number",
        r"vertex indices must be integers; got '12' \(a string\)",
        _with_sphere("index_quoted_number", attachments=[{"bone": GOOD_BONE, "vertices": ["12"]}]),
    ),
    Case(
        "index_fraction",
        r"vertex indices must be integers; got 2\.9 \(a number\)",
        _with_sphere("index_fraction", attachments=[{"bone": GOOD_BONE, "vertices": [2.9]}]),
    ),
    Case(
        "index_boolean",
        r"vertex indices must be integers; got True \(a boolean\)",
        _with_sphere("index_boolean", attachments=[{"bone": GOOD_BONE, "vertices": [True]}]),
    ),
    Case(
        "index_1e20",
        r"1 vertex indices out of range 0\.\.41 \(e\.g\. 100000000000000000000\)",
        _with_sphere("index_1e20", attachments=[{"bone": GOOD_BONE, "vertices": [10**20]}]),
    ),
    Case(
        "tendon_indices_a_string",
        r"tendon: 'vertices' must be a list of vertex indices, not a string",
        _with_sphere("tendon_indices_a_string", tendons=[{"vertices": "1,2,3"}]),
    ),
    Case(
        "attached_to_unknown_bone",
        r"attachment to 'femur_l': no object of that name in the manifest",
        _with_sphere("attached_to_unknown_bone", attachments=[{"bone": "femur_l", "vertices": [1, 2]}]),
    ),
    Case(
        "attached_to_itself",
        r"attachment to 'attached_to_itself': an object cannot be attached to itself",
        _with_sphere("attached_to_itself", attachments=[{"bone": "attached_to_itself", "vertices": [1]}]),
    ),
    Case(
        "attached_to_a_muscle",
        r"attachment to 'good_muscle': that object is a muscle, not a bone",
        _with_sphere("attached_to_a_muscle", attachments=[{"bone": GOOD_MUSCLE, "vertices": [1]}]),
    ),
    Case(
        "missing_tendon_a_number",
        r"'missing_tendon' must be \{\"towards\": bone name\}; got 5",
        _with_sphere("missing_tendon_a_number", missing_tendon=5),
    ),
    Case(
        "tendon_towards_itself",
        r"missing_tendon: a tendon cannot grow towards the object itself",
        _with_sphere("tendon_towards_itself", missing_tendon={"towards": "tendon_towards_itself"}),
    ),
    Case(
        "tendon_towards_a_muscle",
        r"missing_tendon towards 'good_muscle': that object is a muscle, not a bone",
        _with_sphere("tendon_towards_a_muscle", missing_tendon={"towards": GOOD_MUSCLE}),
    ),
    Case(
        "duplicate_name",
        r"object 'good_bone', stage import: the name is already used by entry 1",
        _raw({"name": GOOD_BONE, "role": "bone", "surface": "x.ply"}),
        key=f"{GOOD_BONE} (entry 3)",
    ),
)

#: names that are no file or solver names: the object runs under its output_names() name
NAME_CASES = (
    "../../escape",
    "/tmp/sinew_absolute_escape",
    "a/b",
    "Soleus",
    "soleus",
    "a b",
    "a_b",
    "x" * 300,
    "con",
    "1st_muscle",
    "with space.and.dots",
    "ünïcödé",
)


def name_entries(folder):
    """One small sphere per NAME_CASES name (each in its own slot along y, so they do not overlap)."""
    entries = []
    for i, name in enumerate(NAME_CASES):
        surface = sphere_ply(folder, f"name_case_{i}", 5.0, centre=(-60.0, 15.0 * i, 0.0))
        entries.append({"name": name, "role": "muscle", "surface": surface})
    surface = _off_sphere(folder, "off_sphere")  # an OFF file reads like the others
    entries.append({"name": "off_sphere", "role": "muscle", "surface": surface})
    far = sphere_ply(folder, "far_away", 5.0, centre=(0.0, 0.0, 5000.0))
    entries.append({"name": "far_away", "role": "muscle", "surface": far})
    return entries


#: warnings the object run must give (and still finish the object)
WARNINGS = {"far_away": r"import: far_away: lies \d+ mm from the nearest other object \(more than 1000 mm\)"}


def write_object_corpus(folder, cases=OBJECT_CASES, name="hostile", subdivisions=1):
    """One manifest: the healthy pair (icospheres of ``subdivisions``), every object case, every
    name case; returns its path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = healthy(folder, subdivisions)
    for case in cases:
        entries += case.build(folder)
    entries += name_entries(folder)
    manifest = folder / f"{name}.json"
    manifest.write_text(
        json.dumps(
            {"format": "sinew-dataset/1", "name": name, "units": "mm", "superior": "+z", "objects": entries}, indent=1
        )
    )
    return manifest


def object_key(case, cases=OBJECT_CASES):
    """The report key of a failing object case (entries are numbered in corpus order)."""
    if case.key is None:
        return case.name
    if case.key.startswith("entry "):  # after the two healthy entries, one entry per case before it
        return f"entry {3 + list(cases).index(case)}"
    if case.key.endswith("(entry 3)"):
        return case.key.replace("entry 3", f"entry {3 + list(cases).index(case)}")
    return case.key


# --- whole-manifest cases ---------------------------------------------------------------------


def _manifest(text_or_bytes, name="m.json", surfaces=True):
    def build(folder):
        folder = Path(folder)
        if surfaces:
            healthy(folder)
        path = folder / name
        path.write_bytes(text_or_bytes if isinstance(text_or_bytes, bytes) else text_or_bytes.encode())
        return path

    return build


def _doc(**changes):
    doc = {
        "format": "sinew-dataset/1",
        "name": "m",
        "units": "mm",
        "superior": "+z",
        "objects": [{"name": GOOD_BONE, "role": "bone", "surface": f"{GOOD_BONE}.ply"}],
    }
    doc.update(changes)
    return json.dumps({k: v for k, v in doc.items() if v is not _DROP}, ensure_ascii=False)


_DROP = object()


def _loop(path):
    path.symlink_to(path.name)
    return path


def _manifest_folder(folder):
    path = Path(folder) / "folder.json"
    path.mkdir()
    return path


_GOOD = json.loads(_doc())["objects"]
MANIFEST_CASES = (
    Case(
        "objects_a_dict",
        r"manifest m\.json: 'objects' must be a list of objects, not an object",
        _manifest(_doc(objects={"a": 1})),
    ),
    Case("objects_null", r"'objects' must be a list of objects, not null", _manifest(_doc(objects=None))),
    Case("objects_missing", r"manifest m\.json: no 'objects' list", _manifest(_doc(objects=_DROP))),
    Case("objects_empty", r"manifest m\.json: 'objects' is empty: nothing to run", _manifest(_doc(objects=[]))),
    Case(
        "duplicate_objects_key",
        r"manifest m\.json: duplicate key 'objects' \(JSON keeps only the last one\)",
        _manifest(_doc()[:-1] + ', "objects": []}'),
    ),
    Case("top_level_list", r"the top level must be a JSON object, not a list", _manifest("[]")),
    Case("utf16", r"is UTF-16 \(or UTF-32\) encoded; save it as UTF-8", _manifest(_doc().encode("utf-16"))),
    Case(
        "latin1",
        r"is not UTF-8 \(byte 0xe9 at offset \d+; Latin-1 or Windows-1252\?\); save it as UTF-8",
        _manifest(_doc(name="fémur").encode("latin-1")),
    ),
    Case("manifest_is_a_folder", r"manifest .*folder\.json is a folder, not a file", _manifest_folder),
    Case(
        "manifest_symlink_loop",
        r"manifest .*loop\.json: cannot open it \(Too many levels of symbolic links\)",
        lambda folder: _loop(Path(folder) / "loop.json"),
    ),
    Case(
        "manifest_fifo",
        r"manifest .*fifo\.json is not a regular file",
        lambda folder: os.mkfifo(Path(folder) / "fifo.json") or Path(folder) / "fifo.json",
    ),
    Case("manifest_empty", r"manifest m\.json is not valid JSON: Expecting value", _manifest(b"")),
    Case("manifest_nested_too_deeply", r"manifest m\.json: nested too deeply", _manifest("[" * 100000)),
    Case("manifest_missing", r"manifest not found: .*absent\.json", lambda folder: Path(folder) / "absent.json"),
    Case("invalid_json", r"manifest m\.json is not valid JSON: Expecting", _manifest('{"format": ')),
    Case("nan_constant", r"manifest m\.json: NaN is not a JSON number", _manifest(_doc()[:-1] + ', "x": NaN}')),
    Case(
        "wrong_format",
        r"format must be 'sinew-dataset/1', got 'sinew-dataset/2'",
        _manifest(_doc(format="sinew-dataset/2")),
    ),
    Case("unknown_top_key", r"unknown key 'superiour'", _manifest(_doc(superiour="+z"))),
    Case(
        "superior_garbled",
        r"superior must be one of \+x, -x, \+y, -y, \+z, -z; got '-\+-z'",
        _manifest(_doc(superior="-+-z")),
    ),
    Case("superior_a_number", r"superior must be one of .*; got 5", _manifest(_doc(superior=5))),
    Case("units_inch", r"units must be one of mm, cm, m; got 'inch'", _manifest(_doc(units="inch"))),
    Case("name_a_list", r"name must be a non-empty string; got \[1\]", _manifest(_doc(name=[1]))),
)

PARAMS_CASES = (
    Case(
        "params_not_utf8",
        r"parameter file .*p\.toml is not UTF-8 \(byte 0xe9",
        lambda folder: _params(folder, "smooth_iterations = 5 # é\n".encode("latin-1")),
    ),
    Case(
        "params_a_folder",
        r"parameter file .*p\.toml is a folder, not a file",
        lambda folder: (Path(folder) / "p.toml").mkdir() or Path(folder) / "p.toml",
    ),
    Case(
        "params_unknown_key",
        r"p\.toml: unknown parameter 'smooth_iteration'",
        lambda folder: _params(folder, b"smooth_iteration = 5\n"),
    ),
    Case(
        "params_wrong_table",
        r"p\.toml: smooth_iterations belongs under \[smooth\], not \[tetmesh\]",
        lambda folder: _params(folder, b"[tetmesh]\nsmooth_iterations = 5\n"),
    ),
    Case(
        "params_unknown_table",
        r"p\.toml: unknown table \[smoothing\]",
        lambda folder: _params(folder, b"[smoothing]\nsmooth_iterations = 5\n"),
    ),
    Case(
        "params_fraction_for_count",
        r"parameter smooth_iterations must be a whole number; got 2\.5",
        lambda folder: _params(folder, b"smooth_iterations = 2.5\n"),
    ),
    Case(
        "params_out_of_range",
        r"smooth_iterations=-1 outside 0\.\.100000",
        lambda folder: _params(folder, b"smooth_iterations = -1\n"),
    ),
    Case(
        "params_twice",
        r"p\.toml: smooth_iterations is given twice",
        lambda folder: _params(folder, b"smooth_iterations = 5\n[smooth]\nsmooth_iterations = 6\n"),
    ),
    Case("params_not_toml", r"p\.toml is not valid TOML", lambda folder: _params(folder, b"= = =\n")),
    Case(
        "params_fifo",
        r"parameter file .*p\.toml is not a regular file",
        lambda folder: os.mkfifo(Path(folder) / "p.toml") or Path(folder) / "p.toml",
    ),
    Case(
        "params_huge",
        r"p\.toml is more than 1 MiB: not a parameter file",
        lambda folder: _params(folder, b"#" * (2 << 20)),
    ),
)


def _params(folder, data):
    path = Path(folder) / "p.toml"
    path.write_bytes(data)
    return path


#: bad command lines: ``build(folder)`` returns the arguments after ``run MANIFEST`` (``{out}``: --out)
CLI_CASES = (
    Case("stages_typo", r"unknown stage\(s\) 'smoth'; stages are smooth, hulls", lambda folder: ["--stages", "smoth"]),
    Case("stages_empty", r"unknown stage\(s\) '', ''", lambda folder: ["--stages", ","]),
    Case("workers_zero", r"argument --workers: 0 is less than 1", lambda folder: ["--workers", "0"]),
    Case("workers_text", r"argument --workers: 'many' is not a whole number", lambda folder: ["--workers", "many"]),
    Case("jobs_zero", r"argument --jobs: 0 is less than 1", lambda folder: ["--jobs", "0"]),
    Case("unknown_option", r"unrecognized arguments: --fast", lambda folder: ["--fast"]),
    Case(
        "out_is_a_file",
        r"--out .*taken\.txt is an existing file, not a folder",
        lambda folder: (Path(folder) / "taken.txt").write_text("mine") and ["--out", str(Path(folder) / "taken.txt")],
    ),
)


@contextlib.contextmanager
def read_only(folder):
    """``folder`` made unwritable for this process, even as root (``chattr +i``: root ignores modes)."""
    folder = Path(folder)
    if os.geteuid() == 0:
        subprocess.run(["chattr", "+i", str(folder)], check=True)
    else:
        folder.chmod(0o555)
    try:
        yield folder
    finally:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        else:
            folder.chmod(0o755)


def main(argv=None):
    out = Path((argv or sys.argv[1:] or ["hostile_corpus"])[0])
    manifest = write_object_corpus(out / "objects")
    print(f"wrote {manifest}")
    for group, cases in (
        ("object", OBJECT_CASES),
        ("manifest", MANIFEST_CASES),
        ("params", PARAMS_CASES),
        ("cli", CLI_CASES),
    ):
        for case in cases:
            print(f"{group:9s} {case.name:28s} exit {1 if group == 'object' else case.code}  {case.message}")
    for name in NAME_CASES:
        print(f"name      {name[:40]!r:42s} runs as its output_names() name")
    return 0


if __name__ == "__main__":
    sys.exit(main())
