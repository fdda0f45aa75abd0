"""A deterministic, procedural lower leg: the demo's default input and a fixture with known answers.

Frame and units as the real data: millimetres, +z superior, +y anterior. Every structure is a
swept tube (rings of vertices around a centreline, closed by a pole at each end), so its
geometry is known analytically. Built-in segmentation-like defects:

- noise: every surface carries deterministic radial noise (``NOISE_MM``);
- overlap: ``tibialis_anterior`` penetrates the tibia by ``TA_TIBIA_OVERLAP_MM``;
- fold: ``gastrocnemius`` has a kink in its centreline sharper than its radius, so the inner side
  of the kink passes through itself (as a bad segmentation of a bent muscle does);
- missing tendon: ``soleus`` ends ``SOLEUS_GAP_MM`` above the top of the foot bone (``calcaneus``)
  and carries ``missing_tendon`` towards it;
- attachments: muscle vertices within ``ATTACH_DISTANCE_MM`` of a bone's analytic surface, the
  way the real manifests were derived.
"""

import numpy as np

from .dataset import Attachment, Dataset, SurfaceObject
from .mesh import cross

NOISE_MM = 0.4
SEGMENTS = 64
RING_SPACING_MM = 1.6
ATTACH_DISTANCE_MM = 6.0
FOOT_TOP_Z = 45.0
SOLEUS_BOTTOM_Z = 150.0
SOLEUS_GAP_MM = SOLEUS_BOTTOM_Z - FOOT_TOP_Z
TA_TIBIA_OVERLAP_MM = 4.0

TIBIA = dict(start=(0, 0, 80), end=(0, 0, 420), radius=lambda t: (16 + 4 * t**3, 16 + 4 * t**3))
FIBULA = dict(start=(41, -20, 70), end=(41, -20, 400), radius=lambda t: (7.0, 7.0))
CALCANEUS = dict(start=(14, -75, 22.5), end=(14, 25, 22.5), radius=lambda t: (22.5, 22.5))


def _frame(tangent):
    """Two unit vectors normal to ``tangent`` (k, 3), varying smoothly along a centreline."""
    ref = np.where(np.abs(tangent[:, [0]]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    u = cross(tangent, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, cross(tangent, u)


def swept_tube(
    centre: np.ndarray,
    radii: np.ndarray,
    *,
    segments: int = SEGMENTS,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
    cap_rings: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed tube through the centreline points ``centre`` (k, 3) with elliptic radii (k, 2).

    Each end is closed by ``cap_rings`` rings on a half-ellipsoid and a pole vertex, so the
    ends are round (no needle fans). Vertices: rings of ``segments``, then the two poles.
    Faces point outward.
    """
    centre = np.asarray(centre, dtype=float)
    radii = np.asarray(radii, dtype=float)
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    # rounded ends: rings on a quarter-circle profile beyond each end of the centreline
    a = np.linspace(0, np.pi / 2, cap_rings + 2)[1:-1]
    depth0, depth1 = radii[0].mean(), radii[-1].mean()
    head = centre[0] - tangent[0] * (depth0 * np.sin(a[::-1]))[:, None]
    tail = centre[-1] + tangent[-1] * (depth1 * np.sin(a))[:, None]
    centre = np.concatenate([head, centre, tail])
    radii = np.concatenate([radii[0] * np.cos(a[::-1])[:, None], radii, radii[-1] * np.cos(a)[:, None]])
    tangent = np.concatenate([np.repeat(tangent[:1], cap_rings, 0), tangent, np.repeat(tangent[-1:], cap_rings, 0)])
    u, w = _frame(tangent)
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = (
        centre[:, None, :]
        + radii[:, None, 0:1] * np.cos(phi)[None, :, None] * u[:, None, :]
        + radii[:, None, 1:2] * np.sin(phi)[None, :, None] * w[:, None, :]
    )
    if noise:  # radial noise, fading out towards the poles so the small cap rings cannot fold over
        fade = np.concatenate([np.cos(a[::-1]), np.ones(len(centre) - 2 * cap_rings), np.cos(a)])
        radial = ring - centre[:, None, :]
        amount = rng.normal(0, noise, ring.shape[:2]) * fade[:, None]
        ring += radial / np.linalg.norm(radial, axis=2, keepdims=True) * amount[..., None]
    ends = np.array(
        [head[0] - tangent[0] * depth0 * (1 - np.sin(a[-1])), tail[-1] + tangent[-1] * depth1 * (1 - np.sin(a[-1]))]
    )
    k, s = len(centre), segments
    vertices = np.concatenate([ring.reshape(-1, 3), ends])
    idx = np.arange(k * s).reshape(k, s)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    quads = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    first, last = k * s, k * s + 1
    cap0 = np.stack([np.full(s, first), idx[0, 1:].tolist() + [idx[0, 0]], idx[0]], -1)
    cap1 = np.stack([np.full(s, last), idx[-1], np.roll(idx[-1], -1)], -1)
    faces = np.concatenate([quads, cap0, cap1]).astype(np.int64)
    # orient outward: the sign of the enclosed volume decides
    p = vertices[faces]
    c = centre.mean(0)
    vol = np.einsum("ij,ij->i", p[:, 0] - c, cross(p[:, 1] - c, p[:, 2] - c)).sum()
    if vol < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


def _straight(spec, rng, noise=NOISE_MM):
    start, end = np.asarray(spec["start"], float), np.asarray(spec["end"], float)
    k = max(int(np.linalg.norm(end - start) / RING_SPACING_MM), 4)
    t = np.linspace(0, 1, k)
    centre = start + t[:, None] * (end - start)
    radii = np.array([spec["radius"](x) for x in t])
    return swept_tube(centre, radii, noise=noise, rng=rng), (centre, radii)


def _belly(t, r_max, r_min):
    """A muscle belly: thick in the middle, tapering to ``r_min`` at both ends."""
    return r_min + (r_max - r_min) * np.sin(np.pi * t) ** 0.8


def _distance_to_tube(points, centre, radii):
    """Distance of points to a straight circular tube surface (radius from the nearest ring)."""
    from scipy.spatial import cKDTree

    _, ring = cKDTree(centre).query(points)
    axis = centre[-1] - centre[0]
    axis /= np.linalg.norm(axis)
    rel = points - centre[ring]
    radial = np.linalg.norm(rel - (rel @ axis)[:, None] * axis, axis=1)
    return np.abs(radial - radii[ring].mean(axis=1))


def make_phantom(seed: int = 0) -> Dataset:
    """The phantom as a :class:`~core.dataset.Dataset` (same result for the same seed)."""
    rng = np.random.default_rng(seed)
    (tib_v, tib_f), tib_axis = _straight(TIBIA, rng)
    (fib_v, fib_f), fib_axis = _straight(FIBULA, rng)
    (cal_v, cal_f), _ = _straight(CALCANEUS, rng)

    # soleus: behind tibia and fibula, bottom end 105 mm above the foot bone's top
    t = np.linspace(0, 1, 120)
    # +7: the rounded end
    sol_c = np.stack([14 + 0 * t, -35 + 0 * t, SOLEUS_BOTTOM_Z + 7 + t * (333 - SOLEUS_BOTTOM_Z)], 1)
    sol_r = np.stack([_belly(t, 16, 6), _belly(t, 26, 8)], 1)  # (along y, along x)
    sol_v, sol_f = swept_tube(sol_c, sol_r, noise=NOISE_MM, rng=rng)

    # tibialis anterior: in front of the tibia, pushed into it by TA_TIBIA_OVERLAP_MM
    t = np.linspace(0, 1, 170)
    ta_r = np.stack([_belly(t, 12, 5), _belly(t, 12, 5)], 1)
    ta_y = TIBIA["radius"](0.5)[0] + 12 - TA_TIBIA_OVERLAP_MM
    ta_c = np.stack([0 * t, ta_y + 0 * t, 120 + t * 270], 1)
    ta_v, ta_f = swept_tube(ta_c, ta_r, noise=NOISE_MM, rng=rng)

    # gastrocnemius: behind the soleus, with a kink at z = 330 sharper than its radius (the fold)
    z = np.linspace(240, 430, 120)
    kink = np.clip((z - 330) / 6.0, 0, 1)  # the centreline steps back 14 mm within 6 mm of height
    gas_c = np.stack([10 + 0 * z, -88 + 14 * kink, z], 1)
    tg = (z - z[0]) / (z[-1] - z[0])
    gas_r = np.stack([_belly(tg, 14, 6), _belly(tg, 24, 7)], 1)
    gas_v, gas_f = swept_tube(gas_c, gas_r, noise=NOISE_MM, rng=rng)

    def near(verts, axis_data, zmin=-np.inf, zmax=np.inf):
        d = _distance_to_tube(verts, *axis_data)
        return np.flatnonzero((d < ATTACH_DISTANCE_MM) & (verts[:, 2] > zmin) & (verts[:, 2] < zmax))

    sol_att = [
        Attachment("tibia", near(sol_v, tib_axis, zmin=250)),
        Attachment("fibula", near(sol_v, fib_axis, zmin=250)),
    ]
    ta_att = [Attachment("tibia", near(ta_v, tib_axis, zmin=280))]
    gas_att = [Attachment("tibia", np.flatnonzero(gas_v[:, 2] > 420))]  # its femur is not in the phantom
    ta_tendon = [np.flatnonzero(ta_v[:, 2] < 135)]

    objects = [
        SurfaceObject("tibia", "bone", tib_v, tib_f),
        SurfaceObject("fibula", "bone", fib_v, fib_f),
        SurfaceObject("calcaneus", "bone", cal_v, cal_f),
        SurfaceObject("soleus", "muscle", sol_v, sol_f, attachments=sol_att, missing_tendon="calcaneus"),
        SurfaceObject("tibialis_anterior", "muscle", ta_v, ta_f, attachments=ta_att, tendons=ta_tendon),
        SurfaceObject("gastrocnemius", "muscle", gas_v, gas_f, attachments=gas_att),
    ]
    return Dataset(name="phantom", superior=np.array([0.0, 0.0, 1.0]), objects=objects)


#: What the phantom is built to contain, for tests and for the demo's report.
KNOWN = {
    "bones": ("tibia", "fibula", "calcaneus"),
    "muscles": ("soleus", "tibialis_anterior", "gastrocnemius"),
    "overlap": ("tibialis_anterior", "tibia"),
    "fold": "gastrocnemius",
    "missing_tendon": ("soleus", "calcaneus"),
    "foot_top_z": FOOT_TOP_Z,
}
