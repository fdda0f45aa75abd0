"""Write the minimal example dataset of docs/format.md: ``python docs/example/make_example.py``.

Four coarse structures cut from the project's phantom (core/phantom.py): a tibia and a foot bone,
a soleus attached to the tibia that ends 100 mm above the foot (``missing_tendon``), and a
tibialis anterior that overlaps the tibia and carries a tendon region. 16 vertices around,
rings every 8 mm, so the whole example is ~120 kB of text and runs through every stage in
well under a minute. The files are committed; tests/core/test_docs_example.py checks that this
script still writes them byte for byte.
"""

import json
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from core.phantom import _belly, swept_tube  # noqa: E402

SEGMENTS = 16
RING_MM = 8.0


def tube(start, end, radius):
    """A closed tube along a straight centreline; ``radius(t)`` -> (r along one axis, r along the other)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    t = np.linspace(0, 1, max(int(np.linalg.norm(end - start) / RING_MM), 4))
    centre = start + t[:, None] * (end - start)
    radii = np.array([radius(x) for x in t])
    return swept_tube(centre, radii, segments=SEGMENTS, cap_rings=3)


def write_obj(path, vertices, faces):
    lines = [f"# {path.stem}: Sinew example surface, millimetres, +z superior"]
    lines += [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def build():
    """{name: (vertices, faces)} and the manifest."""
    surfaces = {
        "tibia": tube((0, 0, 80), (0, 0, 420), lambda t: (16 + 4 * t**3, 16 + 4 * t**3)),
        "calcaneus": tube((14, -75, 22.5), (14, 25, 22.5), lambda t: (22.5, 22.5)),
        "soleus": tube((14, -35, 157), (14, -35, 333), lambda t: (_belly(t, 16, 6), _belly(t, 26, 8))),
        "tibialis_anterior": tube((0, 26, 120), (0, 26, 390), lambda t: (_belly(t, 12, 5), _belly(t, 12, 5))),
    }
    sol_v, ta_v = surfaces["soleus"][0], surfaces["tibialis_anterior"][0]
    # the soleus's top back against the tibia; the tibialis anterior's top along its overlap
    soleus_on_tibia = np.flatnonzero((sol_v[:, 2] > 260) & (sol_v[:, 1] > -30))
    ta_on_tibia = np.flatnonzero((ta_v[:, 2] > 300) & (ta_v[:, 1] < 26))
    ta_tendon = np.flatnonzero(ta_v[:, 2] < 140)
    manifest = {
        "format": "sinew-dataset/1",
        "name": "example_leg",
        "units": "mm",
        "superior": "+z",
        "description": "docs/format.md's minimal example: four coarse structures of the Sinew phantom, "
        "written by docs/example/make_example.py",
        "objects": [
            {"name": "tibia", "role": "bone", "surface": "surfaces/tibia.obj"},
            {"name": "calcaneus", "role": "bone", "surface": "surfaces/calcaneus.obj"},
            {
                "name": "soleus",
                "role": "muscle",
                "surface": "surfaces/soleus.obj",
                "attachments": [{"bone": "tibia", "vertices": soleus_on_tibia.tolist()}],
                "missing_tendon": {"towards": "calcaneus"},
            },
            {
                "name": "tibialis_anterior",
                "role": "muscle",
                "surface": "surfaces/tibialis_anterior.obj",
                "attachments": [{"bone": "tibia", "vertices": ta_on_tibia.tolist()}],
                "tendons": [{"vertices": ta_tendon.tolist()}],
            },
        ],
    }
    return surfaces, manifest


def write(folder=HERE):
    folder = Path(folder)
    (folder / "surfaces").mkdir(parents=True, exist_ok=True)
    surfaces, manifest = build()
    for name, (v, f) in surfaces.items():
        write_obj(folder / "surfaces" / f"{name}.obj", v, f)
    text = json.dumps(manifest, indent=1)
    # vertex lists on one line each: the manifest stays readable
    text = re.sub(r"\[\s*([0-9,\s]+?)\s*\]", lambda m: "[" + ", ".join(m[1].replace(",", " ").split()) + "]", text)
    (folder / "example_leg.json").write_text(text + "\n")
    return folder / "example_leg.json"


if __name__ == "__main__":
    print(write(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE))
