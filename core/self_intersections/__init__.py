"""Self-intersection removal and degenerate triangles (paper 3.5), subtraction fallback (3.6).

The paper adapts Jung et al.'s region growing: start from a seed triangle that is surely on the
valid outside (eq. 5-7), grow over valid triangles, and at an intersection curve cross over onto the
valid continuation, so inverted folds are left out.  Here "valid" is made precise with the
winding number of the input: the output bounds the region where the winding number is positive.

1. Intersecting triangle pairs are found with k-d trees over face bounding spheres (long faces cut
   into pieces, so a fold's 20 mm walls do not meet thousands of faces), integer and plane tests
   that drop most candidates cheaply, and a vectorised Moller-style interval test.
2. The triangles of those pairs are split along the intersection curves (every curve point is keyed
   by what made it: an edge crossing a face, or three faces meeting), so neighbouring splits agree
   exactly and the split mesh is conforming; each split face is re-triangulated with an exact
   constrained Delaunay triangulation in its own parameter space (:mod:`core.cdt`, the same
   triangles CGAL's ``Constrained_Delaunay_triangulation_2`` gives, in pure Python).
3. The split mesh falls apart into patches bounded by the curves.  One generalised winding number
   per patch tells on which side of it the input's inside lies; patches with winding 0 in front and
   1 behind bound the positive-winding region and are valid.
4. Region growing from the paper's seed over valid patches gathers the shell(s).

The modules follow these steps: ``detection`` (1), ``degenerate`` (ε_e, ε_α cleanup),
``prepare`` (holes and orientation through core.repair; the seed), ``arrangement`` (2),
``removal`` (3-4, and the subtraction fallback of 3.6); ``records`` holds the result records.
Winding numbers are mesh-wide: :func:`core.mesh.winding_numbers`.

Configurations that are not in general position (coplanar overlaps, a vertex exactly on another
triangle, curves through vertices) are resolved by moving the vertices involved by ~1e-5 of an
edge length and trying again; everything away from the intersections keeps its exact positions.
"""

from ..mesh import winding_numbers
from .degenerate import clean_degenerate
from .detection import crosses_near, find_intersections_between, find_self_intersections
from .prepare import seed_face
from .records import DEFAULT, STAGE, DegenerateResult, SelfIntersectionResult
from .removal import clean_as_stored, remove_self_intersections, subtract_by_region_growing

__all__ = [
    "DEFAULT",
    "STAGE",
    "DegenerateResult",
    "SelfIntersectionResult",
    "clean_as_stored",
    "clean_degenerate",
    "crosses_near",
    "find_intersections_between",
    "find_self_intersections",
    "remove_self_intersections",
    "seed_face",
    "subtract_by_region_growing",
    "winding_numbers",
]
