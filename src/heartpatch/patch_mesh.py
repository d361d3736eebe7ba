"""Mesh operations for the infarct study: wall distance, chronic thinning and the epicardial patch layer.

SPEC 4 and 5 need three things from the mesh that a finite-element library does not provide:

* **distance along the wall** from the infarct centre: geodesic distance on the epicardium (fast marching
  with a virtual-source update, exact on flat triangulations), carried through the wall to every node by its
  nearest epicardial point, or the Euclidean distance to the transmural segment through the centre;
  :func:`wall_distance`;
* **chronic thinning** (SPEC 4): :func:`thin_infarct` moves the LV endocardium towards the epicardium by
  ``fraction`` x local wall thickness in the core, C1 (cosine) tapered to zero through the border zone, and
  extends the motion harmonically into the wall;
* **the surface patch** (SPEC 5): :func:`add_surface_patch` extrudes the epicardial triangles inside the
  patch radius along the outward normal into a lens-shaped layer (cell tag PATCH = 2) that shares its nodes
  with the epicardium, and :func:`surface_patch_microstructure` gives the merged mesh its fibres (the local
  epicardial fibre direction in the layer).

The mesh is handled as global numpy arrays (:class:`MeshArrays`, gathered on every rank); new meshes are
built serially on rank 0 and distributed by ``dolfinx.mesh.create_mesh``. Lengths in mm.
"""

from __future__ import annotations

import dataclasses
import hashlib
import heapq
import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import basix.ufl
import dolfinx
import ufl
from dolfinx.graph import adjacencylist
from dolfinx.io import distribute_entity_data
from mpi4py import MPI
from scipy.spatial import cKDTree

from heartpatch.errors import ConfigError, MeshError, MissingTagError
from heartpatch.geometry import check_tetrahedra

if TYPE_CHECKING:
    from heartpatch.geometry import Geometry
    from heartpatch.microstructure import Microstructure
    from heartpatch.config import InfarctSpec

MYOCARDIUM = 1
"""Cell tag of native myocardium (``heartpatch.geometry`` convention)."""
PATCH = 2
"""Cell tag of the epicardial (surface) patch layer (SPEC 5)."""

MAX_CENTRE_OFFSET = 5.0
"""How far [mm] an infarct/patch centre may lie from the LV epicardium."""



# ==============================================================================================================
# The mesh as global arrays
# ==============================================================================================================
@dataclass
class MeshArrays:
    """A tetrahedral mesh as global arrays (identical on every rank).

    Attributes
    ----------
    points : (N, 3) float
        Node coordinates [mm], indexed by the global geometry node number.
    cells : (M, 4) int64
        Tetrahedra as node numbers.
    cell_values : (M,) int32
        Cell tag of every tetrahedron (MYOCARDIUM = 1, PATCH = 2, ...; 0 if untagged).
    facets : (F, 3) int64
        Tagged triangles as node numbers (each triangle once).
    facet_values : (F,) int32
        Their facet tag.
    """

    points: npt.NDArray[np.float64]
    cells: npt.NDArray[np.int64]
    cell_values: npt.NDArray[np.int32]
    facets: npt.NDArray[np.int64]
    facet_values: npt.NDArray[np.int32]

    def facets_tagged(self, markers: dict[str, int], *names: str) -> npt.NDArray[np.int64]:
        """The triangles carrying any of the named facet tags (names absent from ``markers`` are skipped)."""
        ids = [markers[n] for n in names if n in markers]
        return self.facets[np.isin(self.facet_values, ids)]

    def nodes_tagged(self, markers: dict[str, int], *names: str) -> npt.NDArray[np.int64]:
        """Sorted node numbers on the named facet tags."""
        return np.unique(self.facets_tagged(markers, *names))


def _node_numbering(mesh: dolfinx.mesh.Mesh) -> npt.NDArray[np.int64]:
    """Global number of every local (owned + ghost) geometry node."""
    imap = mesh.geometry.index_map()
    n = imap.size_local + imap.num_ghosts
    return imap.local_to_global(np.arange(n, dtype=np.int32)).astype(np.int64)


def gather_points_and_cells(mesh: dolfinx.mesh.Mesh) -> tuple[np.ndarray, np.ndarray]:
    """All node coordinates (N, 3) and tetrahedra (M, 4; global node numbers, global cell order), every rank."""
    comm = mesh.comm
    gid = _node_numbering(mesh)
    n_own = mesh.geometry.index_map().size_local
    n_cells = mesh.topology.index_map(3).size_local
    parts = comm.allgather((gid[:n_own], np.asarray(mesh.geometry.x[:n_own, :3], dtype=np.float64),
                            gid[mesh.geometry.dofmaps[0][:n_cells]]))
    points = np.zeros((mesh.geometry.index_map().size_global, 3))
    for g, x, _ in parts:
        points[g] = x
    return points, np.concatenate([p[2] for p in parts]).astype(np.int64)


def gather_mesh(geometry: Geometry) -> MeshArrays:
    """Collect the distributed mesh and its tags into global arrays, available on every rank."""
    mesh = geometry.mesh
    comm = mesh.comm
    gid = _node_numbering(mesh)
    points, cells = gather_points_and_cells(mesh)

    n_cells = mesh.topology.index_map(3).size_local
    cell_values = np.zeros(n_cells, dtype=np.int32)
    ct = geometry.cell_tags
    if ct is not None:
        own = ct.indices < n_cells
        cell_values[ct.indices[own]] = ct.values[own]

    ft = geometry.facet_tags
    mesh.topology.create_connectivity(2, 3)
    if ft is not None and len(ft.indices) > 0:
        facets = gid[dolfinx.mesh.entities_to_geometry(mesh, 2, ft.indices.astype(np.int32))]
        facet_values = np.asarray(ft.values, dtype=np.int32)
    else:
        facets = np.zeros((0, 3), dtype=np.int64)
        facet_values = np.zeros(0, dtype=np.int32)

    parts = comm.allgather((cell_values, facets, facet_values))
    cell_values = np.concatenate([p[0] for p in parts]).astype(np.int32)
    facets = np.concatenate([p[1] for p in parts]).astype(np.int64)
    facet_values = np.concatenate([p[2] for p in parts]).astype(np.int32)
    if comm.size > 1 and len(facets):  # a facet on a process boundary may be listed by two ranks
        _, first = np.unique(np.sort(facets, axis=1), axis=0, return_index=True)
        facets, facet_values = facets[np.sort(first)], facet_values[np.sort(first)]
    return MeshArrays(points, cells, cell_values, facets, facet_values)


def build_mesh(
    arrays: MeshArrays, comm: MPI.Comm = MPI.COMM_WORLD
) -> tuple[dolfinx.mesh.Mesh, dolfinx.mesh.MeshTags, dolfinx.mesh.MeshTags]:
    """Create an affine tetrahedral dolfinx mesh with cell and facet tags from global arrays.

    The arrays are read on rank 0 only; ``dolfinx.mesh.create_mesh`` partitions and distributes the mesh.
    Returns ``(mesh, cell_tags, facet_tags)``.
    """
    root = comm.rank == 0
    element = basix.ufl.element("Lagrange", "tetrahedron", 1, shape=(3,))
    cells = arrays.cells if root else np.zeros((0, 4), dtype=np.int64)
    x = arrays.points if root else np.zeros((0, 3))
    partitioner = dolfinx.mesh.create_cell_partitioner(dolfinx.mesh.GhostMode.shared_facet, 2)
    mesh = dolfinx.mesh.create_mesh(comm, cells.astype(np.int64), ufl.Mesh(element), x, partitioner)

    def tags(dim: int, entities: np.ndarray, values: np.ndarray) -> dolfinx.mesh.MeshTags:
        if not root:
            entities = np.zeros((0, dim + 1), dtype=np.int64)
            values = np.zeros(0, dtype=np.int32)
        local_entities, local_values = distribute_entity_data(
            mesh, dim, entities.astype(np.int64), values.astype(np.int32)
        )
        mesh.topology.create_connectivity(dim, 3)
        mesh.topology.create_connectivity(dim, 0)
        return dolfinx.mesh.meshtags_from_entities(
            mesh, dim, adjacencylist(local_entities), local_values.astype(np.int32, copy=False)
        )

    cell_tags = tags(3, arrays.cells, arrays.cell_values)
    facet_tags = tags(2, arrays.facets, arrays.facet_values)
    cell_tags.name, facet_tags.name = "cell_tags", "facet_tags"
    return mesh, cell_tags, facet_tags


def derived_geometry(
    geometry: Geometry, arrays: MeshArrays, operation: str, settings: dict[str, Any], **changes: Any
) -> Geometry:
    """A new :class:`~heartpatch.geometry.Geometry` from modified arrays.

    ``operation`` and ``settings`` (JSON-able) are recorded in ``parameters[operation]`` and enter the new
    ``mesh_hash`` (sha256 of the parent hash, the operation and its settings).
    """
    mesh, cell_tags, facet_tags = build_mesh(arrays, geometry.mesh.comm)
    parameters = dict(geometry.parameters)
    parameters[operation] = settings
    blob = json.dumps([geometry.mesh_hash, operation, settings], sort_keys=True, default=float)
    mesh_hash = hashlib.sha256(blob.encode()).hexdigest()
    return dataclasses.replace(
        geometry, mesh=mesh, facet_tags=facet_tags, cell_tags=cell_tags, parameters=parameters,
        mesh_hash=mesh_hash, **changes,
    )


# ----------------------------------------------------------------------------------------------------------
# Nodal (P1 / DG1 / DG0) values <-> global node arrays
# ----------------------------------------------------------------------------------------------------------
def is_degree_one_lagrange(V: dolfinx.fem.FunctionSpace, continuous: bool | None = None) -> bool:
    """True for (blocked) degree-1 Lagrange spaces: P1 (``continuous=True``), DG1 (False) or either (None)."""
    try:
        be = V.ufl_element().basix_element
    except Exception:  # quadrature elements have no basix element
        return False
    if be.family != basix.ElementFamily.P or be.degree != 1:
        return False
    return continuous is None or be.discontinuous != continuous


def _dof_nodes(V: dolfinx.fem.FunctionSpace) -> npt.NDArray[np.int64]:
    """Global geometry node of every local dof (block) of a degree-1 Lagrange space (P1 or DG1).

    For affine tetrahedra the local dofs of a degree-1 Lagrange element and the local geometry nodes follow
    the same reference-vertex order, so the cell dofmaps can be matched entry by entry.
    """
    mesh = V.mesh
    n_cells = mesh.topology.index_map(3).size_local + mesh.topology.index_map(3).num_ghosts
    if not is_degree_one_lagrange(V):
        raise ValueError("expected a degree-1 Lagrange space (P1 or DG1)")
    dofs = V.dofmap.list[:n_cells]
    nodes = mesh.geometry.dofmaps[0][:n_cells]
    n_dofs = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
    out = np.full(n_dofs, -1, dtype=np.int64)
    out[dofs.ravel()] = _node_numbering(mesh)[nodes.ravel()]
    return out


def set_nodal_values(f: dolfinx.fem.Function, values: np.ndarray) -> None:
    """Set a degree-1 Lagrange Function (scalar or vector, P1 or DG1) from values at global nodes."""
    V = f.function_space
    bs = V.dofmap.index_map_bs
    nodes = _dof_nodes(V)
    vals = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    f.x.array[:] = vals[nodes, :bs].ravel()
    f.x.scatter_forward()


def set_cellwise_nodal_values(f: dolfinx.fem.Function, values_per_cell_node: np.ndarray) -> None:
    """Set a scalar DG1 Function from values per (global cell, local vertex): shape (M, 4), cells as gathered."""
    V = f.function_space
    mesh = V.mesh
    cmap = mesh.topology.index_map(3)
    n = cmap.size_local + cmap.num_ghosts
    gcells = cmap.local_to_global(np.arange(n, dtype=np.int32))
    f.x.array[V.dofmap.list[:n].ravel()] = np.asarray(values_per_cell_node)[gcells].ravel()
    f.x.scatter_forward()


def set_cell_values(f: dolfinx.fem.Function, values: np.ndarray) -> None:
    """Set a scalar DG0 Function from values per global cell (cells as gathered)."""
    V = f.function_space
    cmap = V.mesh.topology.index_map(3)
    n = cmap.size_local + cmap.num_ghosts
    gcells = cmap.local_to_global(np.arange(n, dtype=np.int32))
    f.x.array[V.dofmap.list[:n, 0]] = np.asarray(values)[gcells]
    f.x.scatter_forward()


def cell_values(f: dolfinx.fem.Function) -> npt.NDArray[np.float64]:
    """Values of a scalar DG0 Function per global cell (gathered order), on every rank."""
    V = f.function_space
    cmap = V.mesh.topology.index_map(3)
    n = cmap.size_local
    parts = V.mesh.comm.allgather(f.x.array[V.dofmap.list[:n, 0]])
    return np.concatenate(parts)


def nodal_values(f: dolfinx.fem.Function) -> npt.NDArray[np.float64]:
    """Values of a P1 Function at all global nodes, shape (N,) or (N, bs), on every rank."""
    V = f.function_space
    if not is_degree_one_lagrange(V, continuous=True):
        raise ValueError("nodal_values needs a continuous P1 Function")
    bs = V.dofmap.index_map_bs
    nodes = _dof_nodes(V)
    vals = f.x.array.reshape(-1, bs)
    comm = V.mesh.comm
    parts = comm.allgather((nodes, vals[: len(nodes)]))
    n_global = V.mesh.geometry.index_map().size_global
    out = np.zeros((n_global, bs))
    for nd, v in parts:
        out[nd] = v
    return out[:, 0] if bs == 1 else out


# ==============================================================================================================
# Surfaces: faces, normals, closest points, rays
# ==============================================================================================================
def _face_keys(tri: np.ndarray, n_nodes: int) -> np.ndarray:
    s = np.sort(tri, axis=1).astype(np.int64)
    return (s[:, 0] * n_nodes + s[:, 1]) * n_nodes + s[:, 2]


_TET_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def _outward(points: np.ndarray, tri: np.ndarray, apex: np.ndarray) -> np.ndarray:
    """Reorder triangles so their normal (b - a) x (c - a) points away from the opposite tet vertex."""
    a, b, c = (points[tri[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", n, points[apex] - a) > 0
    tri = tri.copy()
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def myocardial_epicardium(arrays: MeshArrays, markers: dict[str, int], patch_id: int = PATCH) -> np.ndarray:
    """Triangles of the myocardium's outer surface, oriented outwards, shape (T, 3).

    That is the EPI-tagged faces of myocardial cells plus, on a mesh with a surface patch, the buried
    myocardium/patch interface. The result is the same before and after :func:`add_surface_patch`.
    """
    myo = arrays.cell_values != patch_id
    n = len(arrays.points)
    cells = arrays.cells
    faces = cells[:, _TET_FACES].reshape(-1, 3)
    apex = cells.reshape(-1)  # face i of a tetrahedron is opposite its vertex i
    keys = _face_keys(faces, n)
    is_myo = np.repeat(myo, 4)
    epi_keys = _face_keys(arrays.facets_tagged(markers, "EPI"), n)
    myo_keys, myo_idx = np.unique(keys[is_myo], return_index=True)
    sel = np.flatnonzero(is_myo)[myo_idx]
    on_epi = np.isin(myo_keys, epi_keys)
    on_patch = np.isin(myo_keys, keys[~is_myo])
    pick = sel[on_epi | on_patch]
    return _outward(arrays.points, faces[pick], apex[pick])


def boundary_faces(cells: np.ndarray, n_nodes: int) -> np.ndarray:
    """Faces of a tetrahedral set that belong to one tetrahedron only (its boundary)."""
    faces = cells[:, _TET_FACES].reshape(-1, 3)
    keys = _face_keys(faces, n_nodes)
    _, idx, counts = np.unique(keys, return_index=True, return_counts=True)
    return faces[idx[counts == 1]]


def triangle_normals(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Unit normals (b - a) x (c - a) / |...| of triangles."""
    a, b, c = (points[tri[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    return n / np.linalg.norm(n, axis=1)[:, None]


def vertex_normals(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of an oriented triangulation, shape (N, 3) (zero off the surface)."""
    a, b, c = (points[tri[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)  # |n| = 2 area
    out = np.zeros_like(points)
    for i in range(3):
        np.add.at(out, tri[:, i], n)
    norm = np.linalg.norm(out, axis=1)
    ok = norm > 0
    out[ok] /= norm[ok, None]
    return out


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
    seeds = np.unique(np.concatenate([tri[vt_tris[starts[v]:starts[v + 1]]].ravel() for v in seed_tri]))
    foot = proj.foot[0]
    dist[seeds] = np.linalg.norm(points[seeds] - foot, axis=1)

    P = points.tolist()
    T = tri.tolist()
    D = dist.tolist()
    accepted = np.zeros(n, dtype=bool)
    accepted[seeds] = True
    heap = []

    def update_neighbours(v):
        for t in vt_tris[starts[v]:starts[v + 1]]:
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


# ==============================================================================================================
# The infarct centre on the LV wall and the distance along the wall
# ==============================================================================================================
@dataclass
class WallPoint:
    """A point on the LV free-wall epicardium and the transmural segment through it.

    Attributes
    ----------
    epi : (3,) float
        Its projection on the epicardium [mm].
    normal : (3,) float
        Outward unit epicardial normal there.
    thickness : float
        Wall thickness [mm]: distance from ``epi`` along ``-normal`` to the LV endocardium.
    endo : (3,) float
        The point where that segment meets the LV endocardium.
    """

    epi: np.ndarray
    normal: np.ndarray
    thickness: float
    endo: np.ndarray


def default_infarct_centre(geometry: Geometry) -> np.ndarray:
    """The default infarct centre: the mid-ventricular anterolateral LV free-wall landmark (SPEC 4)."""
    lm = getattr(geometry, "landmarks", None) or {}
    if "lv_free_wall_mid" not in lm:
        raise ConfigError(
            "infarct.centre: this mesh has no 'lv_free_wall_mid' landmark, so the default infarct centre is "
            "unknown; give infarct.centre = [x, y, z] (mm), a point on the LV free-wall epicardium"
        )
    return np.asarray(lm["lv_free_wall_mid"], dtype=float)


def require_facet_tags(geometry: Geometry, arrays: MeshArrays, *names: str, source: str = "the mesh") -> None:
    """Raise :class:`MissingTagError` for the first named facet tag that is unknown or tags no facet."""
    present = set(np.unique(arrays.facet_values).tolist())
    for name in names:
        if name not in geometry.markers or geometry.markers[name] not in present:
            raise MissingTagError(name, geometry.markers, source)


def locate_on_lv_wall(
    arrays: MeshArrays, markers: dict[str, int], centre: np.ndarray, what: str = "infarct.centre"
) -> WallPoint:
    """Project a centre onto the epicardium and check that it lies on the LV wall.

    Raises :class:`ConfigError` if the centre is more than :data:`MAX_CENTRE_OFFSET` from the epicardium,
    or if the inward normal through it reaches the RV endocardium first (the point is on the RV) or no
    endocardium at all.
    """
    centre = np.asarray(centre, dtype=float).reshape(3)
    epi = myocardial_epicardium(arrays, markers)
    proj = project_to_surface(centre[None], arrays.points, epi)
    offset = float(proj.distance[0])
    where = f"{what} = [{centre[0]:.1f}, {centre[1]:.1f}, {centre[2]:.1f}] mm"
    if offset > MAX_CENTRE_OFFSET:
        raise ConfigError(
            f"{where} is {offset:.1f} mm from the epicardium; it must lie on the LV free-wall epicardium "
            f"(within {MAX_CENTRE_OFFSET:.0f} mm)"
        )
    foot = proj.foot[0]
    normals = vertex_normals(arrays.points, epi)
    normal = proj.interpolate(epi, normals)[0]
    normal /= np.linalg.norm(normal)
    lv = arrays.facets_tagged(markers, "LV_ENDO")
    rv = arrays.facets_tagged(markers, "RV_ENDO")
    t_lv, _ = ray_first_hit(foot, -normal, arrays.points, lv)
    t_rv, _ = ray_first_hit(foot, -normal, arrays.points, rv) if len(rv) else (math.inf, -1)
    if t_rv < t_lv:
        raise ConfigError(f"{where} lies on the RV wall; the infarct must be on the LV wall (SPEC 4)")
    if not math.isfinite(t_lv):
        raise ConfigError(f"{where}: the wall normal through it does not reach the LV endocardium; "
                          "choose a point on the LV free wall")
    return WallPoint(epi=foot, normal=normal, thickness=t_lv, endo=foot - t_lv * normal)


def wall_distance(
    arrays: MeshArrays, markers: dict[str, int], wall_point: WallPoint, mode: str = "geodesic", reach: float = math.inf
) -> np.ndarray:
    """Distance [mm] of every mesh node from the infarct centre, measured along the wall (SPEC 4).

    ``mode = "geodesic"``: the geodesic distance on the epicardium from the centre to the node's nearest
    epicardial point, so the region is transmural (a column of wall under a geodesic disc).
    ``mode = "euclidean"``: the Euclidean distance to the transmural segment through the centre (from the
    epicardium to the LV endocardium along the wall normal): a capsule-shaped transmural region.

    Distances beyond ``reach`` (plus two surface-edge lengths) are not computed accurately: they are only
    guaranteed to be larger than ``reach``.
    """
    x = arrays.points
    if mode == "euclidean":
        a, b = wall_point.epi, wall_point.endo
        ab = b - a
        s = np.clip((x - a) @ ab / (ab @ ab), 0.0, 1.0)
        return np.linalg.norm(x - (a + s[:, None] * ab), axis=1)
    if mode != "geodesic":
        raise ConfigError(f"infarct.distance = {mode!r}: allowed are 'geodesic', 'euclidean'")
    epi = myocardial_epicardium(arrays, markers)
    edge = float(np.max(np.linalg.norm(x[epi[:, 1]] - x[epi[:, 0]], axis=1)))
    g = geodesic_distance(x, epi, wall_point.epi, stop=reach + 2.0 * edge)
    g[~np.isfinite(g)] = 1e6
    proj = project_to_surface(x, x, epi)
    return proj.interpolate(epi, g)


def check_inside_heart(
    arrays: MeshArrays, markers: dict[str, int], distance: np.ndarray, radius: float, what: str
) -> None:
    """Raise :class:`ConfigError` if a region of ``radius`` around the centre reaches the base plane."""
    base = arrays.nodes_tagged(markers, "BASE")
    if len(base) and float(np.min(distance[base])) < radius:
        raise ConfigError(
            f"{what} = {radius:g} mm reaches the base (valve plane) at {float(np.min(distance[base])):.1f} mm "
            "from the centre; move the centre towards the apex or reduce the radius"
        )


# ==============================================================================================================
# Element quality
# ==============================================================================================================
def signed_volumes(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Signed volumes [mm^3] of tetrahedra (positive for right-handed vertex order)."""
    a, b, c, d = (points[cells[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def mean_ratio(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Mean-ratio quality eta = 12 (3|V|)^(2/3) / sum of squared edge lengths: 1 regular, 0 degenerate."""
    v = np.abs(signed_volumes(points, cells))
    p = points[cells]
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    l2 = sum(np.sum((p[:, i] - p[:, j]) ** 2, axis=1) for i, j in edges)
    return 12.0 * (3.0 * v) ** (2.0 / 3.0) / l2


# ==============================================================================================================
# Chronic thinning (SPEC 4)
# ==============================================================================================================
def cosine_taper(d: np.ndarray, r_core: float, r_border: float) -> np.ndarray:
    """C1 taper: 1 for d <= r_core, (1 + cos(pi (d - r_core)/(r_border - r_core)))/2 in the border zone, 0 beyond."""
    s = np.clip((np.asarray(d) - r_core) / (r_border - r_core), 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * s))


def harmonic_extension(arrays: MeshArrays, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Extend nodal displacements given on the ``fixed`` nodes into the mesh: -div(k grad u) = 0.

    P1 stiffness with the element weight k = 1/|K| (cell volume), the usual mesh-motion choice that makes
    small cells move more rigidly. Assembled and solved serially with scipy (sparse LU), identically on every
    rank. Returns the displacement (N, 3) [mm].
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    x, cells = arrays.points, arrays.cells
    n = len(x)
    p = x[cells]  # (M, 4, 3)
    J = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)  # columns = edges
    Jinv = np.linalg.inv(J)  # row i: gradient of barycentric coordinate i + 1
    G = np.concatenate([-Jinv.sum(axis=1, keepdims=True), Jinv], axis=1)  # (M, 4, 3) basis gradients
    # integral over K of (1/|K|) grad phi_i . grad phi_j = G G^T
    Ke = np.einsum("mik,mjk->mij", G, G)
    rows = np.repeat(cells, 4, axis=1).ravel()
    cols = np.tile(cells, (1, 4)).ravel()
    A = sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(n, n))
    used = np.zeros(n, dtype=bool)
    used[cells.ravel()] = True
    is_fixed = np.zeros(n, dtype=bool)
    is_fixed[fixed] = True
    free = np.flatnonzero(used & ~is_fixed)
    u = np.zeros((n, 3))
    u[fixed] = values
    if len(free):
        A_ff = A[free][:, free].tocsc()
        rhs = -(A[free][:, fixed] @ values)
        solve = spla.factorized(A_ff)
        u[free] = np.column_stack([solve(rhs[:, i]) for i in range(3)])
    return u


def thin_infarct(geometry: Geometry, infarct: InfarctSpec, fraction: float = 0.378) -> Geometry:
    """The chronically thinned morphology (SPEC 4): the fibrotic wall thinned from the endocardium.

    Every LV endocardial node at wall distance d from the infarct centre moves towards its nearest
    epicardial point q by ``fraction * w(d) * (q - x)``: the local wall thickness |q - x| shrinks by
    ``fraction`` in the core (d <= core_radius) and by a C1 cosine taper w(d) through the border zone
    (w = 1 at core_radius, 0 at border_radius, zero slope at both). The epicardium, the base and the RV stay
    fixed, and the displacement is extended into the wall harmonically (:func:`harmonic_extension`), so the
    topology and all tags are unchanged.

    Parameters
    ----------
    geometry
        Acute morphology with LV_ENDO, EPI and BASE tags.
    infarct : heartpatch.tissue.InfarctSpec
        Centre (None: :func:`default_infarct_centre`), core_radius and border_radius [mm], distance mode.
    fraction
        Thinning as a fraction of the local wall thickness (paper: 37.8 %).

    Returns
    -------
    Geometry with the moved nodes, the same tags, ``parameters["thinning"]`` and a new ``mesh_hash``.

    Raises
    ------
    MissingTagError, ConfigError (centre off the LV wall, border zone reaching the base), MeshError (an
    element inverted by the motion).
    """
    if not 0.0 <= fraction < 1.0:
        raise ConfigError(f"thinning fraction = {fraction}: must be in [0, 1)")
    arrays = gather_mesh(geometry)
    markers = geometry.markers
    require_facet_tags(geometry, arrays, "LV_ENDO", "EPI", "BASE", source="the mesh to thin")
    centre = default_infarct_centre(geometry) if infarct.centre is None else np.asarray(infarct.centre, float)
    wp = locate_on_lv_wall(arrays, markers, centre)
    d = wall_distance(arrays, markers, wp, infarct.distance, reach=infarct.border_radius)
    check_inside_heart(arrays, markers, d, infarct.border_radius, "infarct.border_radius")

    endo = arrays.nodes_tagged(markers, "LV_ENDO")
    epi = myocardial_epicardium(arrays, markers)
    proj = project_to_surface(arrays.points[endo], arrays.points, epi)
    w = cosine_taper(d[endo], infarct.core_radius, infarct.border_radius)
    u_endo = fraction * w[:, None] * (proj.foot - arrays.points[endo])
    held = np.setdiff1d(arrays.nodes_tagged(markers, "EPI", "BASE", "RV_ENDO"), endo)
    fixed = np.concatenate([endo, held])
    values = np.concatenate([u_endo, np.zeros((len(held), 3))])
    u = harmonic_extension(arrays, fixed, values)

    new_points = arrays.points + u
    v0 = signed_volumes(arrays.points, arrays.cells)
    v1 = signed_volumes(new_points, arrays.cells)
    bad = np.sign(v0) != np.sign(v1)
    if bad.any():
        raise MeshError(f"thinning inverted {int(bad.sum())} elements; reduce the thinning fraction or refine the mesh")
    thinned = dataclasses.replace(arrays, points=new_points)
    settings = {"fraction": fraction, "centre": [float(c) for c in centre], "core_radius": infarct.core_radius,
                "border_radius": infarct.border_radius, "distance": infarct.distance}
    return derived_geometry(geometry, thinned, "thinning", settings)


# ==============================================================================================================
# Surface (epicardial) patch layer (SPEC 5)
# ==============================================================================================================
def lens_thickness(r: np.ndarray, thickness: float, radius: float) -> np.ndarray:
    """Paraboloid lens profile h(r) = thickness (1 - (r/R)^2) for r < R, 0 beyond [mm] (SPEC 5)."""
    r = np.asarray(r, dtype=float)
    return np.where(r < radius, thickness * (1.0 - (r / radius) ** 2), 0.0)


def _split_prisms(bottom: np.ndarray, top: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Split prisms (bottom triangle, top triangle) into tetrahedra, conformingly between neighbours.

    The vertical quad face over the base edge (v, w) is cut by the diagonal from the bottom node of the vertex
    with the smaller ``key`` to the top node of the other; with vertices sorted a < b < c this gives the
    three tetrahedra (a0 b0 c0 c1), (a0 b0 c1 b1), (a0 b1 c1 a1) (Dompierre et al. 1999). Collapsed vertical
    edges (bottom node == top node, the rim of the lens) turn prisms into pyramids or single tetrahedra:
    tetrahedra with a repeated node are dropped.
    """
    order = np.argsort(keys, axis=1)
    r = np.arange(len(bottom))[:, None]
    b, t = bottom[r, order], top[r, order]
    a0, b0, c0 = b.T
    a1, b1, c1 = t.T
    tets = np.concatenate([
        np.stack([a0, b0, c0, c1], axis=1),
        np.stack([a0, b0, c1, b1], axis=1),
        np.stack([a0, b1, c1, a1], axis=1),
    ])
    s = np.sort(tets, axis=1)
    distinct = np.all(s[:, 1:] != s[:, :-1], axis=1)
    return tets[distinct]


def add_surface_patch(
    geometry: Geometry,
    centre: np.ndarray | list[float] | None = None,
    thickness: float = 2.0,
    radius: float = 30.0,
    layers: int = 2,
    min_height: float | None = None,
) -> Geometry:
    """Bond a lens-shaped epicardial patch layer to the heart (SPEC 5); one connected, conforming mesh.

    The layer covers the geodesic disc of ``radius`` R on the epicardium around ``centre`` with thickness
    h(r) = thickness (1 - (r/R)^2) (:func:`lens_thickness`; r = geodesic distance along the epicardium). Each
    epicardial node with h >= ``min_height`` is extruded along its outward vertex normal into a stack of
    nodes at heights h k / n_v, k = 1..n_v, with n_v = min(layers, ceil(layers h / thickness)) so the layer
    elements keep a thickness of about thickness / layers; nodes with h < ``min_height`` (the rim) are not
    extruded ("collapsed"), so the layer thins to exactly zero over the last ring of epicardial triangles
    instead of ending in a step, and no element degenerates. The prisms are split into tetrahedra by the
    global-node-order rule of :func:`_split_prisms` (conforming between neighbours).

    The epicardial nodes are shared (the patch is bonded), the new cells are tagged PATCH = 2, and the EPI
    facet tag is moved from the buried interface to the outer surface of the layer; the exposed epicardium
    keeps it. Works on any morphology (acute or thinned: only the epicardium is used).

    Parameters
    ----------
    geometry
        Heart mesh with EPI and BASE tags (and LV_ENDO, to check the centre is on the LV wall).
    centre
        Patch centre [mm] on the LV epicardium; default: the infarct default centre.
    thickness
        Lens thickness at the centre [mm] (paper: 2 mm).
    radius
        Lens radius R along the epicardium [mm] (paper: 30 mm, covering the border zone).
    layers
        Number of element layers at the centre.
    min_height
        Rim cut-off [mm] below which nodes are collapsed; default 5 % of ``thickness``.

    Returns
    -------
    Geometry with ``markers["PATCH"] = 2``, ``parameters["surface_patch"]``, landmark ``"patch_centre"``.
    """
    if thickness <= 0 or radius <= 0 or layers < 1:
        raise ConfigError("patch.thickness and patch.radius must be > 0 and layers >= 1")
    arrays = gather_mesh(geometry)
    markers = geometry.markers
    require_facet_tags(geometry, arrays, "EPI", "BASE", "LV_ENDO", source="the mesh for the surface patch")
    cell_markers = dict(getattr(geometry, "cell_markers", None) or {"MYOCARDIUM": MYOCARDIUM})
    patch_id = cell_markers.setdefault("PATCH", PATCH)
    if np.any(arrays.cell_values == patch_id):
        raise ConfigError("this geometry already has a surface patch (cells tagged PATCH)")
    centre = default_infarct_centre(geometry) if centre is None else np.asarray(centre, float)
    wp = locate_on_lv_wall(arrays, markers, centre, what="patch centre")
    min_height = 0.05 * thickness if min_height is None else float(min_height)

    x = arrays.points
    epi = myocardial_epicardium(arrays, markers)
    edge = float(np.max(np.linalg.norm(x[epi[:, 1]] - x[epi[:, 0]], axis=1)))
    g = geodesic_distance(x, epi, wp.epi, stop=radius + 2.0 * edge)
    base_nodes = arrays.nodes_tagged(markers, "BASE")
    if np.any(g[base_nodes] < radius):
        raise ConfigError(f"patch.radius = {radius:g} mm reaches the base (valve plane); move the patch centre "
                          "towards the apex or reduce the radius")
    h = np.where(np.isfinite(g), lens_thickness(np.where(np.isfinite(g), g, radius), thickness, radius), 0.0)
    lifted = h >= min_height
    extruded = epi[lifted[epi].any(axis=1)]
    if len(extruded) == 0:
        raise ConfigError(f"patch.radius = {radius:g} mm covers no epicardial node; increase it")
    normals = vertex_normals(x, epi)

    # node stacks: level k of vertex v at height h_v * min(k, n_v) / n_v
    n_layers = np.where(lifted, np.clip(np.ceil(layers * h / thickness - 1e-9), 1, layers), 0).astype(int)
    stack = np.repeat(np.arange(len(x))[:, None], layers + 1, axis=1)  # level k node of vertex v
    new_points = [x]
    next_id = len(x)
    for v in np.flatnonzero(lifted):
        nv = n_layers[v]
        heights = h[v] * np.arange(1, nv + 1) / nv
        ids = np.arange(next_id, next_id + nv)
        new_points.append(x[v] + heights[:, None] * normals[v])
        stack[v, 1:nv + 1] = ids
        stack[v, nv + 1:] = ids[-1]
        next_id += nv
    points = np.concatenate(new_points)

    tets = []
    for k in range(layers):
        tets.append(_split_prisms(stack[extruded, k], stack[extruded, k + 1], extruded))
    tets = np.concatenate(tets)
    vol = signed_volumes(points, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 1, 3, 2]]
    vol = np.abs(vol)
    if np.min(vol) <= 1e-12 * edge**3:
        raise MeshError("the surface patch layer has degenerate elements; increase min_height")

    top = stack[extruded, layers]
    n = len(points)
    epi_id = markers["EPI"]
    buried = np.isin(_face_keys(arrays.facets, n), _face_keys(extruded, n)) & (arrays.facet_values == epi_id)
    facets = np.concatenate([arrays.facets[~buried], top])
    facet_values = np.concatenate([arrays.facet_values[~buried], np.full(len(top), epi_id, np.int32)])
    cells = np.concatenate([arrays.cells, tets])
    cell_values = np.concatenate([arrays.cell_values, np.full(len(tets), patch_id, np.int32)])
    merged = MeshArrays(points, cells, cell_values, facets, facet_values)
    report = check_tetrahedra(points, cells)
    if not report.valid:
        raise MeshError(
            f"the surface patch layer overlaps the heart ({report.num_folded_facets} folded facets); the epicardium "
            "is too concave under the patch for its thickness; reduce patch.thickness or move the centre"
        )

    landmarks = dict(getattr(geometry, "landmarks", {}) or {})
    landmarks["patch_centre"] = [float(c) for c in wp.epi]
    settings = {"centre": [float(c) for c in centre], "thickness": thickness, "radius": radius,
                "layers": layers, "min_height": min_height}
    return derived_geometry(geometry, merged, "surface_patch", settings, cell_markers=cell_markers, landmarks=landmarks)


def patch_volume(geometry: Geometry) -> float:
    """Volume [mm^3] of the cells tagged PATCH."""
    a = gather_mesh(geometry)
    sel = a.cell_values == (getattr(geometry, "cell_markers", None) or {}).get("PATCH", PATCH)
    return float(np.sum(np.abs(signed_volumes(a.points, a.cells[sel]))))


def surface_patch_microstructure(geometry: Geometry, microstructure: Microstructure) -> Microstructure:
    """Fibres for a mesh with a surface patch, from the P1 fibres of the heart it was built on (SPEC 5).

    Myocardial nodes (the nodes of the original mesh, matched by position) keep their values. Each node of
    the patch layer takes the values at its nearest point on the myocardial epicardium, with the vectors
    projected on the tangent plane there (normal n): the patch fibre is the local epicardial fibre
    direction, e_f = P e_f / |P e_f| with P = I - n n; the sheet is transmural, e_s = e_t = n;
    e_c = P e_c / |P e_c|, e_l = e_t x e_c, e_n = e_f x e_s; ``alpha`` is the helix angle of that e_f.
    Patch coordinates: ``transmural`` = 1 (the layer sits on the epicardium), ``apex_base`` and ``ventricle``
    of the point it is bonded to, ``region`` = LV free wall.

    Parameters
    ----------
    geometry
        The merged mesh from :func:`add_surface_patch`.
    microstructure
        :func:`heartpatch.microstructure.compute_fibers` (``space="P1"``) of the geometry the patch was added
        to (acute or thinned).
    """
    from heartpatch.microstructure import REGION_LV, Microstructure, function_spaces

    if microstructure.space != "P1":
        raise ConfigError(
            f"surface_patch_microstructure needs the fibres of the unpatched heart in space 'P1' (got "
            f"{microstructure.space!r}); compute them with compute_fibers(geometry, space='P1')"
        )
    src_points, src_cells = gather_points_and_cells(microstructure.mesh)
    arrays = gather_mesh(geometry)
    x = arrays.points
    scale = float(np.ptp(x, axis=0).max())
    dist, src = cKDTree(src_points).query(x)
    native = dist < 1e-9 * scale
    vec_names = ("e_f", "e_s", "e_n", "e_c", "e_l", "e_t")
    sca_names = ("alpha", "transmural", "apex_base", "ventricle")
    values = {}
    for name in vec_names + sca_names:
        v = nodal_values(getattr(microstructure, name))
        out = np.zeros((len(x),) + v.shape[1:])
        out[native] = v[src[native]]
        values[name] = out

    cm = dict(getattr(geometry, "cell_markers", None) or {})
    epi = myocardial_epicardium(arrays, geometry.markers, cm.get("PATCH", PATCH))
    layer = np.flatnonzero(~native)
    if not np.all(native[epi]):
        raise MeshError("surface_patch_microstructure: the fibres do not belong to the heart this patch was built on")
    if len(layer):
        proj = project_to_surface(x[layer], x, epi)
        n = proj.interpolate(epi, vertex_normals(x, epi))
        n /= np.linalg.norm(n, axis=1)[:, None]

        def tangent(v):
            v = v - np.einsum("ij,ij->i", v, n)[:, None] * n
            return v / np.linalg.norm(v, axis=1)[:, None]

        e_f = tangent(proj.interpolate(epi, values["e_f"]))
        e_c = tangent(proj.interpolate(epi, values["e_c"]))
        e_l = np.cross(n, e_c)
        layer_values = {
            "e_f": e_f, "e_s": n, "e_n": np.cross(e_f, n), "e_c": e_c, "e_l": e_l, "e_t": n,
            "alpha": np.degrees(np.arctan2(np.einsum("ij,ij->i", e_f, e_l), np.einsum("ij,ij->i", e_f, e_c))),
            "transmural": np.ones(len(layer)),
            "apex_base": proj.interpolate(epi, values["apex_base"]),
            "ventricle": proj.interpolate(epi, values["ventricle"]),
        }
        for name, v in layer_values.items():
            values[name][layer] = v

    mesh = geometry.mesh
    V, S = function_spaces(mesh, "P1")
    fields = {}
    for name in vec_names + sca_names:
        f = dolfinx.fem.Function(V if name in vec_names else S, name=name)
        set_nodal_values(f, values[name])
        fields[name] = f
    # region (DG0): the source cell with the same centroid; the layer is LV free wall
    src_region = cell_values(microstructure.region)
    centroids = x[arrays.cells].mean(axis=1)
    dc, sc = cKDTree(src_points[src_cells].mean(axis=1)).query(centroids)
    region = np.where(dc < 1e-9 * scale, src_region[sc], float(REGION_LV))
    fields["region"] = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, ("DG", 0)), name="region")
    set_cell_values(fields["region"], region)
    return Microstructure(**fields, angles=microstructure.angles, space="P1", apex=microstructure.apex)
