"""Helpers shared by the benchmark scripts: paths, timing, peak memory of a fresh process,
midpoint subdivision, log-log slopes and table printing.

Peak memory is the child's own ``VmHWM`` (high-water resident set, /proc/self/status), read at
the end of the measured call. ``getrusage(RUSAGE_CHILDREN).ru_maxrss`` is not used for it: Linux
folds the RSS the process had before ``exec`` (the forking parent's, for a vfork/fork+exec
child) into ``ru_maxrss``, so a child of a big benchmark process would look as big as its parent.
The numbers include the interpreter, numpy, scipy and the geometry libraries (see
:func:`baseline_rss_mb`).

The machine these run on is usually shared: times are noisy, ratios within ~20 % are a tie.
"""

import argparse
import math
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DATA = SHARED / "data" / "du_visible_human_female_left_leg"
SCENES = SHARED / "data" / "scenes"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from core.mesh import unique_edges  # noqa: E402


def parse_args(doc, extra=None):
    """The scripts' command line: ``--quick`` (a fast smoke run) plus ``extra(parser)``'s options."""
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small inputs and few repeats: a smoke run")
    if extra:
        extra(ap)
    return ap.parse_args()


def best_of(fn, repeat=1):
    """``(fastest seconds, last result)`` of ``repeat`` calls of ``fn()``."""
    best, out = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def subdivided(v, f, times=1):
    """Midpoint subdivision (each triangle -> 4), ``times`` times: same shape, 4x the triangles."""
    for _ in range(times):
        edges, inv = unique_edges(f)
        mid = len(v) + inv.reshape(-1, 3)
        v = np.concatenate([v, v[edges].mean(axis=1)])
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return v, f


def split(v, f, n):
    """Each triangle cut into n² (each edge into n parts, the points on the flat triangle): the
    same shape with n² the triangles, for counts that midpoint subdivision (n = 2, 4, 8, ...)
    does not reach; n = 2^k gives the points of k midpoint subdivisions."""
    if n == 1:
        return v, f
    edges, inv = unique_edges(f)  # half-edge 3i+s of face i: (a,b), (b,c), (c,a)
    edge_of = inv.reshape(-1, 3)
    forward = edges[edge_of][..., 0] == f  # the half-edge runs as its unique edge does
    # the lattice of one triangle: points (j, k), j + k <= n, at a + j/n (b - a) + k/n (c - a)
    j, k = (x.ravel() for x in np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"))
    keep = j + k <= n
    j, k = j[keep], k[keep]
    index = np.full((n + 1, n + 1), -1)
    index[j, k] = np.arange(len(j))
    up = [(a, b) for a in range(n) for b in range(n - a)]
    down = [(a, b) for a in range(n - 1) for b in range(n - 1 - a)]
    cells = np.array(
        [(index[a, b], index[a + 1, b], index[a, b + 1]) for a, b in up]
        + [(index[a + 1, b], index[a + 1, b + 1], index[a, b + 1]) for a, b in down]
    )
    n_edge, inner = n - 1, (n - 1) * (n - 2) // 2
    ids = np.empty((len(f), len(j)), dtype=np.int64)
    corner = {(0, 0): 0, (n, 0): 1, (0, n): 2}
    # per side s (a->b, b->c, c->a): the lattice points on it and their step t from its start
    sides = [(k == 0, j), (j + k == n, k), (j == 0, n - k)]
    interior = (j > 0) & (k > 0) & (j + k < n)
    ids[:, interior] = len(v) + len(edges) * n_edge + np.arange(len(f))[:, None] * inner + np.arange(inner)
    for s, (on, t) in enumerate(sides):
        cols = np.flatnonzero(on & (t > 0) & (t < n))
        step = np.where(forward[:, s, None], t[cols] - 1, n - 1 - t[cols])
        ids[:, cols] = len(v) + edge_of[:, s, None] * n_edge + step
    for (a, b), c in corner.items():
        ids[:, index[a, b]] = f[:, c]
    t = np.arange(1, n)[None, :, None] / n
    on_edges = v[edges[:, 0], None] * (1 - t) + v[edges[:, 1], None] * t
    jj, kk = j[interior, None] / n, k[interior, None] / n
    a, b, c = (v[f[:, s], None] for s in range(3))
    inside = a + jj * (b - a) + kk * (c - a)
    new_v = np.concatenate([v, on_edges.reshape(-1, 3), inside.reshape(-1, 3)])
    return new_v, ids[:, cells].reshape(-1, 3)


def log_log_slope(sizes, values):
    """Exponent k of ``value ~ size**k`` (least squares on the logs); nan with < 2 usable points."""
    x, y = np.asarray(sizes, float), np.asarray(values, float)
    ok = (x > 0) & (y > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def describe_slope(k):
    if math.isnan(k):
        return "n/a"
    if k < 0.3:
        return "flat (fixed cost dominates)"
    if k < 0.8:
        return "sublinear (fixed cost visible)"
    if k <= 1.2:
        return "linear"
    if k <= 1.5:
        return "mildly superlinear"
    return "SUPERLINEAR"


def ratio(peer_s, ours_s):
    """Peer time / Sinew time (> 1: Sinew faster), formatted."""
    if not peer_s or not ours_s or math.isnan(peer_s) or math.isnan(ours_s):
        return "-"
    return f"{peer_s / ours_s:.2f}"


def _numeric(text):
    try:
        float(text)
        return True
    except ValueError:
        return text in ("-", "")


def print_table(headers, rows, title=None):
    """Numbers right-aligned, text left-aligned; floats get about 3 significant digits."""

    def cell(x):
        if isinstance(x, float):
            if math.isnan(x):
                return "-"
            return f"{x:.3f}" if abs(x) < 10 else f"{x:.1f}" if abs(x) < 1000 else f"{x:.0f}"
        return str(x)

    text = [[cell(x) for x in row] for row in rows]
    widths = [max([len(h)] + [len(r[i]) for r in text]) for i, h in enumerate(headers)]
    left = [all(isinstance(r[i], str) and not _numeric(r[i]) for r in rows) for i in range(len(headers))]

    def line(items):
        return "  ".join(s.ljust(w) if lft else s.rjust(w) for s, w, lft in zip(items, widths, left))

    if title:
        print(f"\n{title}")
    print(line(headers))
    print("-" * (sum(widths) + 2 * (len(widths) - 1)))
    for r in text:
        print(line(r))
    sys.stdout.flush()


# --- one call in a fresh process: seconds and peak RSS ------------------------------------------


@dataclass
class Measured:
    result: object
    seconds: float  # the call itself, inside the child (no interpreter start, no imports)
    peak_rss_mb: float  # the child's high-water RSS, including the interpreter and libraries
    error: str = None  # one line if the call raised or the child died


_CHILD = """
import importlib.util, pickle, sys, time
job = sys.argv[1]
with open(job + "/in.pkl", "rb") as fh:
    path, file, function = pickle.load(fh)
    sys.path[:0] = path
    spec = importlib.util.spec_from_file_location("_bench_target", file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    kwargs = pickle.load(fh)
def hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
t = time.perf_counter()
try:
    out = ("ok", getattr(module, function)(**kwargs))
except BaseException as err:
    out = ("error", f"{type(err).__name__}: {getattr(err, 'message', None) or err}")
seconds = time.perf_counter() - t
with open(job + "/out.pkl", "wb") as fh:
    pickle.dump((out, seconds, hwm_mb()), fh, protocol=pickle.HIGHEST_PROTOCOL)
"""


def measure(function, *, timeout=None, **kwargs):
    """Run the module-level ``function(**kwargs)`` in a new interpreter: a :class:`Measured`.

    The function's module is loaded from its file in the child (its ``if __name__ ==
    "__main__"`` block does not run), so functions of the script being run work too."""
    file = sys.modules[function.__module__].__file__
    with tempfile.TemporaryDirectory(prefix="sinew_bench_") as job:
        with open(os.path.join(job, "in.pkl"), "wb") as fh:
            pickle.dump(([str(ROOT), str(Path(file).parent)], file, function.__name__), fh)
            pickle.dump(kwargs, fh, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _CHILD, job],
                timeout=timeout,
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
            )
        except subprocess.TimeoutExpired:
            return Measured(None, math.nan, math.nan, f"timed out after {timeout:.0f} s")
        out_file = os.path.join(job, "out.pkl")
        if not os.path.exists(out_file):
            tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            return Measured(None, math.nan, math.nan, f"child exited with {proc.returncode}: {tail}")
        with open(out_file, "rb") as fh:
            (status, value), seconds, peak = pickle.load(fh)
    if status == "error":
        return Measured(None, seconds, peak, value)
    return Measured(value, seconds, peak)


def import_libraries():
    """Import every library a stage can load (so that children measured against
    :func:`baseline_rss_mb` start from the same floor)."""
    import CGAL.CGAL_Mesh_3  # noqa: F401
    import CGAL.CGAL_Polyhedron_3  # noqa: F401
    import manifold3d  # noqa: F401
    import scipy.sparse  # noqa: F401
    import core.hulls  # noqa: F401
    import core.overlaps  # noqa: F401
    import core.self_intersections  # noqa: F401
    import core.smooth  # noqa: F401
    import core.tetmesh  # noqa: F401


def baseline_rss_mb():
    """Peak RSS of a child that only imports the libraries (:func:`import_libraries`)."""
    return measure(import_libraries).peak_rss_mb


def _tree_rss_mb(root_pid):
    """Summed RSS of ``root_pid`` and all its descendants (from /proc), MB."""
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    page = os.sysconf("SC_PAGE_SIZE")
    total, todo = 0, [root_pid]
    while todo:
        pid = todo.pop()
        todo.extend(children.get(pid, []))
        try:
            total += int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * page
        except (OSError, IndexError, ValueError):
            pass
    return total / 2**20


@dataclass
class CommandRun:
    seconds: float
    tree_peak_mb: float  # the largest summed RSS of the process tree, sampled every 0.2 s
    process_peak_mb: float  # the largest single process's peak RSS (/usr/bin/time -v, else getrusage)
    returncode: int
    output: str


def run_command(cmd, *, cwd=None, timeout=None):
    """Run a command and measure its wall time and memory (:class:`CommandRun`).

    Worker processes run side by side, so the memory that has to fit in the machine is the sum
    over the process tree; ``/usr/bin/time -v`` alone reports the largest single process."""
    gnu_time = Path("/usr/bin/time")
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf, tempfile.TemporaryFile("w+") as log:
        full = ([str(gnu_time), "-v", "-o", tf.name] if gnu_time.exists() else []) + [str(c) for c in cmd]
        t = time.perf_counter()
        proc = subprocess.Popen(full, cwd=cwd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        tree_peak = 0.0
        while proc.poll() is None:
            tree_peak = max(tree_peak, _tree_rss_mb(proc.pid))
            if timeout and time.perf_counter() - t > timeout:
                proc.kill()
                break
            time.sleep(0.2)
        proc.wait()
        seconds = time.perf_counter() - t
        process_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        if gnu_time.exists():
            for line in tf.read().splitlines():
                if "Maximum resident set size" in line:
                    process_peak = int(line.split(":")[-1]) / 1024.0
        log.seek(0)
        output = log.read()
    # /usr/bin/time's own RSS is in the tree sum; it is ~2 MB
    return CommandRun(seconds, tree_peak, process_peak, proc.returncode, output)


def read_real(name):
    """A real surface of the left leg: ``(vertices, faces)``."""
    from core.surface_io import read_surface

    return read_surface(DATA / f"{name}.ply")


def cgal_triangulate(points, segments):
    """:func:`core.cdt.triangulate` done by CGAL's ``Constrained_Delaunay_triangulation_2`` (exact
    predicates), as self-intersection removal did before core.cdt: the reference it is compared
    with and timed against.  Raises ImportError without the ``cgal`` package (none for Python 3.13)."""
    from CGAL.CGAL_Kernel import Point_2
    from CGAL.CGAL_Triangulation_2 import Constrained_Delaunay_triangulation_2

    from core.cdt import ConstraintsCross

    cdt = Constrained_Delaunay_triangulation_2()
    handle = [cdt.insert(Point_2(*xy)) for xy in points]
    for p, q in segments:
        cdt.insert_constraint(handle[p], handle[q])
    if cdt.number_of_vertices() != len(points):
        raise ConstraintsCross("CGAL inserted a vertex where two constraints cross")
    back = {xy: k for k, xy in enumerate(points)}
    triangles = []
    for face in cdt.finite_faces():
        corners = [face.vertex(k).point() for k in range(3)]
        triangles.append(tuple(back[(p.x(), p.y())] for p in corners))
    return triangles
