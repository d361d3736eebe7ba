"""Array-level operations on tetrahedral meshes and triangulated surfaces (numpy/scipy, lengths in mm).

The one home of the mesh arithmetic the geometry, tissue and rendering modules share:

* gathering a distributed dolfinx mesh's node coordinates and tetrahedra (:func:`gather_points_and_cells`,
  global node numbers from :func:`global_node_numbers`);
* tetrahedron faces (:data:`TET_FACES`, :func:`face_keys`, :func:`boundary_faces`, :func:`orient_away`);
* normals: :func:`triangle_area_normals` (area-weighted, of triangles given by their corner coordinates),
  :func:`triangle_unit_normals` (unit, of triangles given by node numbers), :func:`vertex_normals`;
* tetrahedron measures: :func:`signed_volumes`, and the two quality measures :func:`radius_ratio`
  (3 r_in / r_circ, the one the mesh checks report) and :func:`mean_ratio` (12 (3|V|)^(2/3) / sum l^2);
* closest points and rays: :func:`closest_point_on_triangles`, :func:`project_to_surface`
  (:class:`SurfaceProjection`), :func:`ray_first_hit`;
* :func:`geodesic_distance` on a triangulated surface (fast marching).

Triangles are either index arrays ``tri`` (T, 3) into a ``points`` (N, 3) array, or coordinate arrays
``tris`` (T, 3, 3); every function says which. The right-hand normal of triangle (a, b, c) is
(b - a) x (c - a).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import dolfinx
from scipy.spatial import cKDTree

TET_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
"""Local vertex numbers of the four faces of a tetrahedron; face i is opposite vertex i."""

_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


# ==============================================================================================================
# Gathering a distributed mesh
# ==============================================================================================================
def global_node_numbers(mesh: dolfinx.mesh.Mesh) -> npt.NDArray[np.int64]:
    """Global number of every local (owned + ghost) geometry node of ``mesh``, shape (n_local,)."""
    imap = mesh.geometry.index_map()
    n = imap.size_local + imap.num_ghosts
    return imap.local_to_global(np.arange(n, dtype=np.int32)).astype(np.int64)


def gather_points_and_cells(
    mesh: dolfinx.mesh.Mesh, root: int | None = None
) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """All node coordinates and tetrahedra of a distributed mesh.

    Parameters
    ----------
    mesh
        An affine tetrahedral dolfinx mesh.
    root
        ``None``: the arrays on every rank; a rank number: on that rank only, ``(None, None)`` elsewhere.

    Returns
    -------
    points : (N, 3) float64
        Node coordinates, indexed by global geometry node number.
    cells : (M, 4) int64
        Tetrahedra as global node numbers, in global cell order (rank by rank, owned cells).
    """
    comm = mesh.comm
    gid = global_node_numbers(mesh)
    n_own = mesh.geometry.index_map().size_local
    n_cells = mesh.topology.index_map(3).size_local
    part = (
        gid[:n_own],
        np.asarray(mesh.geometry.x[:n_own, :3], dtype=np.float64),
        gid[mesh.geometry.dofmaps[0][:n_cells]],
    )
    if root is None:
        parts = comm.allgather(part)
    else:
        parts = comm.gather(part, root=root)
        if comm.rank != root:
            return None, None
    points = np.zeros((mesh.geometry.index_map().size_global, 3))
    for g, x, _ in parts:
        points[g] = x
    return points, np.concatenate([p[2] for p in parts]).astype(np.int64)


# ==============================================================================================================
# Faces
# ==============================================================================================================
def face_keys(tri: np.ndarray, n_nodes: int) -> npt.NDArray[np.int64]:
    """One integer per triangle, independent of its vertex order (for matching faces between arrays).

    Parameters
    ----------
    tri : (T, 3) int
        Triangles as node numbers below ``n_nodes``.
    n_nodes : int
        Number of nodes (the key is the sorted triple in base ``n_nodes``).
    """
    s = np.sort(tri, axis=1).astype(np.int64)
    return (s[:, 0] * n_nodes + s[:, 1]) * n_nodes + s[:, 2]


def boundary_faces(cells: np.ndarray, n_nodes: int) -> np.ndarray:
    """Faces (F, 3) of a set of tetrahedra (M, 4) that belong to one tetrahedron only: its boundary."""
    faces = cells[:, TET_FACES].reshape(-1, 3)
    keys = face_keys(faces, n_nodes)
    _, idx, counts = np.unique(keys, return_index=True, return_counts=True)
    return faces[idx[counts == 1]]


def orient_away(points: np.ndarray, tri: np.ndarray, apex: np.ndarray) -> np.ndarray:
    """Triangles reordered so their right-hand normal points away from the node ``apex`` (e.g. the opposite
    vertex of their tetrahedron, which makes the normal point out of the tissue).

    Parameters
    ----------
    points : (N, 3)
    tri : (T, 3) int
        Triangles as node numbers.
    apex : (T,) int
        One node per triangle, off its plane.

    Returns
    -------
    (T, 3) int, a copy with the flipped rows' last two nodes swapped.
    """
    a, b, c = (points[tri[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", n, points[apex] - a) > 0
    tri = tri.copy()
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


# ==============================================================================================================
# Normals
# ==============================================================================================================
def triangle_area_normals(tris: np.ndarray) -> np.ndarray:
    """Area-weighted normals (T, 3) of triangles given by their corners ``tris`` (T, 3, 3).

    (b - a) x (c - a) / 2: the normal's length is the triangle's area, so sums over a surface are its
    vector area and ``norm(axis=1)`` gives the areas.
    """
    return 0.5 * np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])


def triangle_unit_normals(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Unit normals (T, 3) (b - a) x (c - a) / |...| of triangles ``tri`` (T, 3) given as node numbers."""
    n = triangle_area_normals(points[tri])
    return n / np.linalg.norm(n, axis=1)[:, None]


def vertex_normals(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Unit vertex normals (N, 3) of an oriented triangulation ``tri`` (T, 3), zero off the surface.

    Each vertex takes the normalized sum of the area-weighted normals (:func:`triangle_area_normals`) of
    its triangles.
    """
    n = triangle_area_normals(points[tri])
    out = np.zeros_like(points)
    for i in range(3):
        np.add.at(out, tri[:, i], n)
    norm = np.linalg.norm(out, axis=1)
    ok = norm > 0
    out[ok] /= norm[ok, None]
    return out


# ==============================================================================================================
# Tetrahedron measures
# ==============================================================================================================
def signed_volumes(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Signed volumes (M,) [mm^3] of tetrahedra (M, 4): (b - a) . ((c - a) x (d - a)) / 6.

    Positive for right-handed vertex order.
    """
    a, b, c, d = (points[cells[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def radius_ratio(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Normalized radius ratio 3 r_in / r_circ (M,) of tetrahedra (M, 4): 1 regular, 0 flat.

    r_in = 3 |V| / (total face area), r_circ from the circumcentre
    c - a = (|e1|^2 e2 x e3 + |e2|^2 e3 x e1 + |e3|^2 e1 x e2) / (2 e1 . e2 x e3); degenerate cells give 0.
    This is the quality :class:`heartpatch.geometry.MeshReport` reports.
    """
    a, b, c, d = (points[cells[:, i]] for i in range(4))
    e1, e2, e3 = b - a, c - a, d - a
    vol6 = np.einsum("ij,ij->i", e1, np.cross(e2, e3))
    area = (
        sum(
            np.linalg.norm(
                np.cross(
                    points[cells[:, f[1]]] - points[cells[:, f[0]]], points[cells[:, f[2]]] - points[cells[:, f[0]]]
                ),
                axis=1,
            )
            for f in TET_FACES
        )
        / 2.0
    )
    l1, l2, l3 = (np.einsum("ij,ij->i", e, e)[:, None] for e in (e1, e2, e3))
    circ = l1 * np.cross(e2, e3) + l2 * np.cross(e3, e1) + l3 * np.cross(e1, e2)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_in = np.abs(vol6) / 2.0 / area
        r_circ = np.linalg.norm(circ, axis=1) / (2.0 * np.abs(vol6))
        return np.nan_to_num(3.0 * r_in / r_circ, nan=0.0, posinf=0.0)


def mean_ratio(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Mean-ratio quality eta = 12 (3|V|)^(2/3) / sum of squared edge lengths (M,): 1 regular, 0 degenerate.

    A different measure from :func:`radius_ratio` (both are 1 for the regular tetrahedron; the mean ratio
    penalizes slivers less).
    """
    v = np.abs(signed_volumes(points, cells))
    p = points[cells]
    l2 = sum(np.sum((p[:, i] - p[:, j]) ** 2, axis=1) for i, j in _EDGES)
    return 12.0 * (3.0 * v) ** (2.0 / 3.0) / l2


# ==============================================================================================================
# Closest points on a surface, rays
# ==============================================================================================================
def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest points of p to triangles (a, b, c), row by row (Ericson, Real-Time Collision Detection 5.1.5).

    Returns ``(q, bary)``: the closest points (n, 3) and their barycentric coordinates (n, 3).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        bary = np.stack([1.0 - vb * denom - vc * denom, vb * denom, vc * denom], axis=1)  # interior
        # edge regions (checked in reverse priority, vertex regions last so they win)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        bary[m] = np.stack([np.zeros(m.sum()), 1 - t_bc[m], t_bc[m]], axis=1)
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        bary[m] = np.stack([1 - t_ac[m], np.zeros(m.sum()), t_ac[m]], axis=1)
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        bary[m] = np.stack([1 - t_ab[m], t_ab[m], np.zeros(m.sum())], axis=1)
    for m, k in (((d6 >= 0) & (d5 <= d6), 2), ((d3 >= 0) & (d4 <= d3), 1), ((d1 <= 0) & (d2 <= 0), 0)):
        bary[m] = np.eye(3)[k]
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


@dataclass
class SurfaceProjection:
    """Nearest points of query points on a triangulated surface.

    Attributes
    ----------
    triangle : (n,) int
        Index of the triangle holding the nearest point.
    bary : (n, 3) float
        Barycentric coordinates of the nearest point in that triangle.
    foot : (n, 3) float
        The nearest points [mm].
    distance : (n,) float
        Distances to them [mm].
    """

    triangle: np.ndarray
    bary: np.ndarray
    foot: np.ndarray
    distance: np.ndarray

    def interpolate(self, tri: np.ndarray, vertex_values: np.ndarray) -> np.ndarray:
        """Barycentric interpolation of values given at the surface's vertices (global node numbering)."""
        v = vertex_values[tri[self.triangle]]  # (n, 3) or (n, 3, k)
        if v.ndim == 2:
            return np.einsum("ij,ij->i", self.bary, v)
        return np.einsum("ij,ijk->ik", self.bary, v)


def project_to_surface(points: np.ndarray, surf_points: np.ndarray, tri: np.ndarray, k: int = 12) -> SurfaceProjection:
    """Nearest point on the triangulation ``tri`` (node numbers into ``surf_points``) of every query point.

    Candidates are the ``k`` triangles with the nearest centroids, which contains the exact nearest
    triangle on smooth surfaces meshed with well-shaped triangles.
    """
    points = np.atleast_2d(points)
    a, b, c = (surf_points[tri[:, i]] for i in range(3))
    tree = cKDTree((a + b + c) / 3.0)
    k = min(k, len(tri))
    _, cand = tree.query(points, k=k)
    cand = cand.reshape(len(points), k)
    rep = np.repeat(points, k, axis=0)
    flat = cand.ravel()
    q, bary = closest_point_on_triangles(rep, a[flat], b[flat], c[flat])
    dist = np.linalg.norm(rep - q, axis=1).reshape(-1, k)
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(points)) * k + best
    return SurfaceProjection(flat[rows], bary[rows], q[rows], dist[np.arange(len(points)), best])


def ray_first_hit(origin: np.ndarray, direction: np.ndarray, points: np.ndarray, tri: np.ndarray):
    """First intersection of the ray origin + t direction (t > 0) with triangles (Moeller-Trumbore).

    Returns ``(t, index)``; ``(inf, -1)`` if the ray misses every triangle.
    """
    a, b, c = (points[tri[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    if len(tri) == 0:
        return math.inf, -1
    pv = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = origin - a
        u = np.einsum("ij,ij->i", tv, pv) * inv
        qv = np.cross(tv, e1)
        v = (qv @ direction) * inv
        t = np.einsum("ij,ij->i", e2, qv) * inv
    eps = 1e-9
    ok = (np.abs(det) > 1e-14) & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t > 1e-9)
    if not ok.any():
        return math.inf, -1
    i = np.flatnonzero(ok)[np.argmin(t[ok])]
    return float(t[i]), int(i)


# ==============================================================================================================
# Geodesic distance on a triangulated surface (fast marching)
# ==============================================================================================================
def _virtual_source_update(pa, pb, pc, da, db):
    """Distance at C through triangle (A, B, C) from known distances at A and B.

    The front is modelled as a point source S unfolded into the plane of the triangle, on the other side of
    AB than C, with |SA| = da and |SB| = db. If the straight line S -> C crosses the edge AB the distance is
    |SC| (exact for a point source on a flat surface); otherwise the front reaches C along an edge.
    """
    ab = (pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
    ac = (pc[0] - pa[0], pc[1] - pa[1], pc[2] - pa[2])
    L = math.sqrt(ab[0] ** 2 + ab[1] ** 2 + ab[2] ** 2)
    lac = math.sqrt(ac[0] ** 2 + ac[1] ** 2 + ac[2] ** 2)
    bc = (pc[0] - pb[0], pc[1] - pb[1], pc[2] - pb[2])
    lbc = math.sqrt(bc[0] ** 2 + bc[1] ** 2 + bc[2] ** 2)
    edge = min(da + lac, db + lbc)
    cx = (ac[0] * ab[0] + ac[1] * ab[1] + ac[2] * ab[2]) / L
    cy2 = lac * lac - cx * cx
    if cy2 <= 0.0:
        return edge
    cy = math.sqrt(cy2)
    sx = (da * da - db * db + L * L) / (2.0 * L)
    sy2 = da * da - sx * sx
    if sy2 < 0.0:
        return edge
    sy = -math.sqrt(sy2)
    x_cross = sx + (cx - sx) * (-sy) / (cy - sy)
    if 0.0 <= x_cross <= L:
        return min(edge, math.sqrt((cx - sx) ** 2 + (cy - sy) ** 2))
    return edge


def geodesic_distance(points: np.ndarray, tri: np.ndarray, source: np.ndarray, stop: float = math.inf) -> np.ndarray:
    """Geodesic distance [mm] from a point on a triangulated surface to every surface vertex.

    Fast marching (Kimmel & Sethian 1998) with the virtual-source triangle update of
    :func:`_virtual_source_update`. The vertices of the triangle holding the source and their neighbours
    start with their Euclidean distance to the source (geodesic and chord agree to ~d^3/(24 R^2)).

    Parameters
    ----------
    points : (N, 3)
        Node coordinates (global numbering; only the nodes of ``tri`` are used).
    tri : (T, 3)
        Triangles as node numbers.
    source : (3,)
        A point on (or next to) the surface; it is projected onto it.
    stop : float
        March only until this distance [mm]; farther vertices get ``inf``.

    Returns
    -------
    (N,) array, ``inf`` off the surface and beyond ``stop``.
    """
    n = len(points)
    dist = np.full(n, math.inf)
    if len(tri) == 0:
        return dist
    proj = project_to_surface(np.asarray(source, float)[None], points, tri)
    # vertex -> triangles
    order = np.argsort(tri.ravel(), kind="stable")
    vt_nodes = tri.ravel()[order]
    vt_tris = order // 3
    starts = np.searchsorted(vt_nodes, np.arange(n + 1))
    seed_tri = tri[proj.triangle[0]]
    seeds = np.unique(np.concatenate([tri[vt_tris[starts[v] : starts[v + 1]]].ravel() for v in seed_tri]))
    foot = proj.foot[0]
    dist[seeds] = np.linalg.norm(points[seeds] - foot, axis=1)

    P = points.tolist()
    T = tri.tolist()
    D = dist.tolist()
    accepted = np.zeros(n, dtype=bool)
    accepted[seeds] = True
    heap = []

    def update_neighbours(v):
        for t in vt_tris[starts[v] : starts[v + 1]]:
            a, b, c = T[t]
            for w in (a, b, c):
                if w == v or accepted[w]:
                    continue
                u = a + b + c - v - w
                if accepted[u]:
                    cand = _virtual_source_update(P[v], P[u], P[w], D[v], D[u])
                else:
                    pv, pw = P[v], P[w]
                    cand = D[v] + math.dist(pv, pw)
                if cand < D[w]:
                    D[w] = cand
                    heapq.heappush(heap, (cand, w))

    for v in seeds:
        update_neighbours(v)
    while heap:
        d, v = heapq.heappop(heap)
        if accepted[v] or d > D[v]:
            continue
        if d > stop:
            break
        accepted[v] = True
        update_neighbours(v)
    out = np.asarray(D)
    out[~accepted] = math.inf
    return out
