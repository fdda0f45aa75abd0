"""Label map -> surfaces: Sinew (marching tetrahedra, sub-voxel, closed) vs scikit-image and PyMCubes alone.

    python bench/bench_labelmap.py [--quick]

The lower leg (vhf_lower_leg_l) voxelised at 1 x 1 x 4 mm and at 0.5 mm isotropic on a rotated,
mirrored grid (tests/labelmap_data.py). For each structure: Sinew's ``label_surface`` (padded mask,
blurred-mask vertex placement, largest piece) against ``skimage.measure.marching_cubes`` and
``mcubes.marching_cubes`` on the same padded mask (level 0.5, no blur), both placed with the same
affine. Printed: seconds for all structures, ratios (> 1: Sinew faster), faces, and the mean
distance of each result to the original surfaces. Peers that are not installed are left out.
``--quick``: 1 x 1 x 4 mm only.
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SCENES, best_of, parse_args, print_table, ratio  # noqa: E402

from core.labelmap import label_surface  # noqa: E402
from tests.labelmap_data import distances, scene_labelmap  # noqa: E402


def _placed(vertices, faces, affine, offset):
    world = (vertices + offset - 1.0) @ affine[:3, :3].T + affine[:3, 3]
    return world, faces


def peers():
    out = {}
    try:
        from skimage.measure import marching_cubes

        out["scikit-image"] = lambda m: marching_cubes(m.astype(np.float32), 0.5)[:2]
    except ImportError:
        pass
    try:
        import mcubes

        out["PyMCubes"] = lambda m: mcubes.marching_cubes(m.astype(np.float32), 0.5)
    except ImportError:
        pass
    return out


def main():
    args = parse_args(__doc__)
    from scipy import ndimage

    spacings = [(1.0, 1.0, 4.0)] if args.quick else [(1.0, 1.0, 4.0), (0.5, 0.5, 0.5)]
    others = peers()
    rows = []
    for spacing in spacings:
        scene = scene_labelmap(SCENES / "vhf_lower_leg_l.json", spacing=np.array(spacing))
        labels = list(enumerate(scene.names, 1))
        masks = []
        for value, name in labels:
            mask = scene.data == value
            box = ndimage.find_objects(mask.astype(np.uint8))[0]
            masks.append((name, mask[box], np.array([s.start for s in box])))

        def ours(masks=masks, affine=scene.affine):
            return [label_surface(m, affine, offset=o) for _, m, o in masks]

        t_ours, surfaces = best_of(ours)
        d_ours = np.mean(
            [distances(s.vertices, s.faces, scene.surfaces[n])[0] for (n, _, _), s in zip(masks, surfaces)]
        )
        row = [
            f"{spacing[0]:g}x{spacing[1]:g}x{spacing[2]:g} mm",
            int(scene.data.size),
            t_ours,
            sum(len(s.faces) for s in surfaces),
            round(float(d_ours), 3),
        ]
        for run in others.values():
            t_peer, results = best_of(lambda run=run, masks=masks: [run(np.pad(m, 1)) for _, m, _ in masks])
            placed = [
                _placed(np.asarray(v, float), np.asarray(f), scene.affine, o)
                for (_, _, o), (v, f) in zip(masks, results)
            ]
            d_peer = np.mean([distances(v, f, scene.surfaces[n])[0] for (n, _, _), (v, f) in zip(masks, placed)])
            row += [t_peer, ratio(t_peer, t_ours), sum(len(f) for _, f in placed), round(float(d_peer), 3)]
        rows.append(row)
    headers = ["grid", "voxels", "sinew s", "sinew faces", "sinew mean mm"]
    for name in others:
        headers += [f"{name} s", f"{name}/sinew", f"{name} faces", f"{name} mean mm"]
    print_table(headers, rows, title="label map -> surfaces, all structures (ratios > 1: Sinew faster; noisy)")
    if not others:
        print("(scikit-image and PyMCubes are not installed: Sinew alone)")


if __name__ == "__main__":
    main()
