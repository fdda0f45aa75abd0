"""Splitting along the intersection curves: each split face re-triangulated by core.cdt."""

import numpy as np

from .. import mesh
from ..cdt import ConstraintsCross, OutsideTriangle, triangulate
from .detection import _face_frames
from .records import _NotGeneric

# ----------------------------------------------------------------------------------------------
# splitting along intersection curves


class _Arrangement:
    """Intersection points and curves of a set of intersecting pairs, then the split mesh."""

    def __init__(self, v, f, pairs, gtol):
        self.v, self.f, self.gtol = v, f, gtol
        m = len(f)
        self.m = m
        self.edges, he_edge = mesh.unique_edges(f)
        self.fe = he_edge.reshape(m, 3)
        order = np.argsort(he_edge, kind="stable")
        self.edge_faces = (order // 3).reshape(-1, 2)
        self.n, self.o = _face_frames(v, f)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.corner = np.stack([a, b, c], axis=1)
        inward = mesh.cross(self.n[:, None, :], np.roll(self.corner, -1, axis=1) - self.corner)
        self.inward = inward / np.maximum(np.linalg.norm(inward, axis=2, keepdims=True), 1e-300)
        self._close_pairs(pairs)

    def _edge_dist(self, faces, points):
        """Signed distances (k, 3) of points to the edge lines of faces, positive inside."""
        return np.einsum("kij,kij->ki", points[:, None, :] - self.corner[faces], self.inward[faces])

    def _test_keys(self, keys):
        """Which (edge, face) keys are proper crossings; raises _NotGeneric near degeneracy."""
        m, v, f, g = self.m, self.v, self.f, self.gtol
        e, face = keys // m, keys % m
        ia, ib = self.edges[e, 0], self.edges[e, 1]
        a, b = v[ia], v[ib]
        da = np.einsum("ij,ij->i", a, self.n[face]) - self.o[face]
        db = np.einsum("ij,ij->i", b, self.n[face]) - self.o[face]
        a_on = (f[face] == ia[:, None]).any(axis=1)
        b_on = (f[face] == ib[:, None]).any(axis=1)
        da[a_on] = 0.0
        db[b_on] = 0.0
        crossing = da * db < 0
        t = np.where(crossing, da / np.where(crossing, da - db, 1.0), 0.0)
        x = a + (b - a) * t[:, None]
        dist = self._edge_dist(face, x).min(axis=1)
        bad = crossing & (np.abs(dist) <= g) | crossing & ((np.abs(da) <= g) | (np.abs(db) <= g))
        for end, d_end, on in ((a, da, a_on), (b, db, b_on)):
            near = ~on & (np.abs(d_end) <= g)
            if near.any():
                bad |= near & (self._edge_dist(face, end).min(axis=1) > -g)
        if bad.any():
            e_bad = e[bad]
            raise _NotGeneric(np.concatenate([face[bad], self.edge_faces[e_bad].ravel()]))
        hit = crossing & (dist > g)
        return hit, x, t

    def _pair_keys(self, pairs):
        m = self.m
        a, b = pairs[:, 0], pairs[:, 1]
        return np.concatenate([self.fe[a] * m + b[:, None], self.fe[b] * m + a[:, None]], axis=1)

    def _close_pairs(self, pairs):
        """Grow the pair set until every true crossing's faces are paired with the crossed face."""
        m = self.m
        pair_set = np.unique(np.sort(pairs, axis=1)[:, 0] * m + np.sort(pairs, axis=1)[:, 1])
        for _ in range(50):
            pairs = np.stack([pair_set // m, pair_set % m], axis=1)
            keys = np.unique(self._pair_keys(pairs).ravel())
            hit, x, t = self._test_keys(keys)
            true_keys = keys[hit]
            e, face = true_keys // m, true_keys % m
            more = np.concatenate(
                [np.stack([self.edge_faces[e, 0], face], axis=1), np.stack([self.edge_faces[e, 1], face], axis=1)]
            )
            more = np.sort(more, axis=1)
            grown = np.union1d(pair_set, more[:, 0] * m + more[:, 1])
            if len(grown) == len(pair_set):
                break
            pair_set = grown
        else:
            raise _NotGeneric(pairs.ravel())
        self.keys, self.key_point, self.key_t = true_keys, x[hit], t[hit]
        # endpoints of every pair's segment
        pk = self._pair_keys(pairs)
        pos = np.searchsorted(true_keys, pk)
        pos = np.minimum(pos, max(len(true_keys) - 1, 0))
        found = (true_keys[pos] == pk) if len(true_keys) else np.zeros(pk.shape, dtype=bool)
        count = found.sum(axis=1)
        shared = self.f[pairs[:, 0]][:, :, None] == self.f[pairs[:, 1]][:, None, :]
        n_shared = shared.any(axis=2).sum(axis=1)
        segment = ((count == 2) & (n_shared == 0)) | ((count == 1) & (n_shared == 1))
        empty = count == 0
        if (~segment & ~empty).any():
            raise _NotGeneric(pairs[~segment & ~empty].ravel())
        n_v = len(self.v)
        pid = n_v + pos  # point id of key endpoints
        ends = np.full((len(pairs), 2), -1, dtype=np.int64)
        sel = np.flatnonzero(segment)
        for r in sel.tolist():
            ids = pid[r][found[r]].tolist()
            if len(ids) == 1:  # crossing neighbours: starts at the shared vertex
                fa = self.f[pairs[r, 0]]
                ids.insert(0, int(fa[shared[r].any(axis=1)][0]))
            ends[r] = ids
        self.pairs, self.ends = pairs[sel], ends[sel]

    def _triple_points(self):
        """Points where three mutually intersecting faces meet (on all three segments)."""
        partners = {}
        for a, b in self.pairs.tolist():
            partners.setdefault(a, set()).add(b)
            partners.setdefault(b, set()).add(a)
        triples = []
        for a, b in self.pairs.tolist():
            for c in partners[a] & partners[b]:
                if c > b:
                    triples.append((a, b, c))
        if not triples:
            return np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3))
        tri = np.asarray(triples, dtype=np.int64)
        normals = self.n[tri]
        det = np.linalg.det(normals)
        if (np.abs(det) < 1e-9).any():
            raise _NotGeneric(tri[np.abs(det) < 1e-9].ravel())
        p = np.linalg.solve(normals, self.o[tri][:, :, None])[:, :, 0]
        dist = np.stack([self._edge_dist(tri[:, k], p).min(axis=1) for k in range(3)], axis=1)
        if (np.abs(dist) <= self.gtol).any():
            raise _NotGeneric(tri[(np.abs(dist) <= self.gtol).any(axis=1)].ravel())
        inside = (dist > self.gtol).all(axis=1)
        return tri[inside], p[inside]

    def split(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Split mesh: (vertices, faces, parent face of each face, input faces that were split)."""
        v, f, m = self.v, self.f, self.m
        triples, triple_p = self._triple_points()
        n_v, n_k = len(v), len(self.keys)
        points = np.vstack([v, self.key_point, triple_p])
        # polylines: segment endpoints plus the triple points on them, in order along the segment
        on_segment = {}
        for t, (a, b, c) in enumerate(triples.tolist()):
            for pair in ((a, b), (a, c), (b, c)):
                on_segment.setdefault(pair, []).append(n_v + n_k + t)
        polylines = {}
        for (a, b), (e0, e1) in zip(self.pairs.tolist(), self.ends.tolist()):
            inner = on_segment.get((a, b), [])
            if inner:
                direction = points[e1] - points[e0]
                inner = sorted(inner, key=lambda q: float(np.dot(points[q] - points[e0], direction)))
            polylines[(a, b)] = [e0] + inner + [e1]
        # which faces to split, and what lies on them
        split_faces = np.unique(self.pairs.ravel())
        boundary = {}  # face -> list of (local edge, param along local edge, id)
        key_e, key_face = self.keys // m, self.keys % m
        for idx, (e, t) in enumerate(zip(key_e.tolist(), self.key_t.tolist())):
            for face in self.edge_faces[e].tolist():
                local = int(np.flatnonzero(self.fe[face] == e)[0])
                forward = f[face, local] == self.edges[e, 0]
                boundary.setdefault(face, []).append((local, t if forward else 1.0 - t, n_v + idx))
        interior = {}
        for idx, face in enumerate(key_face.tolist()):
            interior.setdefault(face, []).append(n_v + idx)
        for t, tri in enumerate(triples.tolist()):
            for face in tri:
                interior.setdefault(face, []).append(n_v + n_k + t)
        lines_of = {}
        for pair, line in polylines.items():
            for face in pair:
                lines_of.setdefault(face, []).append(line)
        new_faces, parents = [], []
        for face in split_faces.tolist():
            c0, c1, c2 = self.corner[face]
            ids = f[face].tolist()
            uv = {ids[0]: (0.0, 0.0), ids[1]: (1.0, 0.0), ids[2]: (0.0, 1.0)}
            along = {0: [], 1: [], 2: []}
            for local, tau, pid in boundary.get(face, []):
                along[local].append((tau, pid))
                if local == 0:
                    uv[pid] = (tau, 0.0)
                elif local == 2:
                    uv[pid] = (0.0, 1.0 - tau)
                elif tau >= 0.5:  # x + y == 1 exactly (Sterbenz)
                    uv[pid] = (1.0 - tau, tau)
                else:
                    x = 1.0 - tau
                    uv[pid] = (x, 1.0 - x)
            inner = interior.get(face, [])
            if inner:
                basis = np.stack([c1 - c0, c2 - c0], axis=1)
                st = np.linalg.lstsq(basis, (points[inner] - c0).T, rcond=None)[0].T
                for pid, (s, t) in zip(inner, st.tolist()):
                    uv[pid] = (s, t)
            if len(set(uv.values())) != len(uv):
                raise _NotGeneric([face])
            order = list(uv)  # the corners first, counter-clockwise
            local_id = {pid: k for k, pid in enumerate(order)}
            segments = []
            for local in range(3):
                chain = [ids[local]] + [p for _, p in sorted(along[local])] + [ids[(local + 1) % 3]]
                segments += [(local_id[p], local_id[q]) for p, q in zip(chain[:-1], chain[1:])]
            for line in lines_of.get(face, []):
                segments += [(local_id[p], local_id[q]) for p, q in zip(line[:-1], line[1:])]
            try:
                triangles = triangulate([uv[pid] for pid in order], segments)
            except (ConstraintsCross, OutsideTriangle):  # curves crossing where no curve point
                raise _NotGeneric([face]) from None  # was computed, or a point off the face
            new_faces += [[order[a], order[b], order[c]] for a, b, c in triangles]
            parents += [face] * len(triangles)
        keep = np.ones(m, dtype=bool)
        keep[split_faces] = False
        out_f = np.vstack([f[keep], np.asarray(new_faces, dtype=np.int64).reshape(-1, 3)])
        parent = np.concatenate([np.flatnonzero(keep), np.asarray(parents, dtype=np.int64)])
        return points, out_f, parent, split_faces
