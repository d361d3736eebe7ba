"""Fibres of a surface-patch heart at its material points, equal to its reference heart's in the myocardium (SPEC 2, 5).

A surface-patch heart (:func:`heartpatch.tissue.surgery.add_surface_patch`) is its reference heart (the same case
without the patch, same morphology) plus a layer of new cells. The fractional recovery of SPEC 9 compares the
two, so outside the layer they must be the same material: the same fibres at the same material points. The
reference evaluates the rule-based fibres at its quadrature points (``compute_fibers(space="Q<n>")``); this
module gives the merged mesh

* in its myocardial cells: the reference's values, copied cell by cell: the cells are matched by centroid (the
  merged mesh renumbers cells and nodes) and, inside a cell, the quadrature points by physical position (so a
  different local vertex order could not swap points; basix's tetrahedral rules up to degree 8 are symmetric,
  above that a permuted cell would be reported);
* in the layer cells: the SPEC 5 rule at their own points: the frame of the nearest point on the myocardial
  epicardium, evaluated there by the LDRB rule (:func:`heartpatch.microstructure.evaluate_fibers`, the same rule
  the myocardium's quadrature points get), projected on the tangent plane (normal n):
  e_f = P e_f / |P e_f| with P = I - n n, e_s = e_t = n, e_n = e_f x e_s, e_c = P e_c / |P e_c|,
  e_l = e_t x e_c, alpha = the helix angle of that e_f.

The P1 coordinates (transmural, apex_base, ventricle) and the DG0 region are transferred node by node and cell
by cell as before (:func:`heartpatch.tissue.surgery.surface_patch_microstructure`): transmural = 1 in the layer,
which is LV free wall. Works for the cell-local fibre spaces ("Q<n>", "DG0"); for "P1" the nodal transfer of
:func:`~heartpatch.tissue.surgery.surface_patch_microstructure` is already exact at the shared nodes.
"""

from __future__ import annotations

import numpy as np

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import dolfinx
import ufl
from basix.ufl import blocked_element
from mpi4py import MPI
from scipy.spatial import cKDTree

from heartpatch.errors import ConfigError, MeshError
from heartpatch.fields import nodal_values, set_nodal_values
from heartpatch.geometry import Geometry
from heartpatch.meshkit import gather_points_and_cells, project_to_surface, vertex_normals
from heartpatch.microstructure import (
    LaplaceCoordinates,
    Microstructure,
    evaluate_fibers,
    function_spaces,
)
from heartpatch.tissue.surgery import patch_heart_region
from heartpatch.tissue.wall import PATCH, gather_mesh, myocardial_epicardium, patch_layer_frame

_VECTORS = Microstructure.VECTORS
_CELLWISE = (*_VECTORS, "alpha")


def cell_points(V: dolfinx.fem.FunctionSpace) -> np.ndarray:
    """Physical coordinates of the dof points of every local cell (owned and ghost), shape (cells, points, 3).

    ``V`` is a cell-local space (quadrature or DG0; scalar or blocked): each dof point belongs to one cell.
    """
    mesh = V.mesh
    W = V if V.dofmap.bs == 3 else dolfinx.fem.functionspace(mesh, blocked_element(V.ufl_element(), shape=(3,)))
    x = dolfinx.fem.Function(W)
    x.interpolate(dolfinx.fem.Expression(ufl.SpatialCoordinate(mesh), W.element.interpolation_points))
    n_cells = mesh.topology.index_map(3).size_local + mesh.topology.index_map(3).num_ghosts
    return x.x.array.reshape(-1, 3)[W.dofmap.list[:n_cells]]


def transfer_cellwise(
    src: dict[str, dolfinx.fem.Function], dst_space: dolfinx.fem.FunctionSpace, tol: float = 1e-9
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Copy the values of cell-local Functions to the cells of another mesh that are the same physical cells.

    ``src`` holds Functions of one cell-local family (e.g. the six fibre vectors and ``alpha`` of a quadrature
    space; vector and scalar twins share one dof numbering) on the source mesh. Every local cell of
    ``dst_space``'s mesh is matched to a source cell by centroid (distance below ``tol`` x the mesh size) and
    its dof points to that cell's dof points by position. Works on any number of ranks (the source cells are
    gathered).

    Returns ``(values, matched)``: per name an array (local dst dof nodes, bs) (rows of unmatched cells are
    NaN), and a bool per local dst cell (owned and ghost).
    """
    first = next(iter(src.values()))
    Vs = first.function_space
    src_mesh, dst_mesh = Vs.mesh, dst_space.mesh
    comm = dst_mesh.comm
    n_own = src_mesh.topology.index_map(3).size_local
    sp = cell_points(Vs)[:n_own]  # (M_s, q, 3)
    sdofs = Vs.dofmap.list[:n_own]
    svals = {k: f.x.array.reshape(-1, f.function_space.dofmap.bs)[sdofs] for k, f in src.items()}
    parts = comm.allgather((sp, svals))
    sp = np.concatenate([p[0] for p in parts])
    svals = {k: np.concatenate([p[1][k] for p in parts]) for k in src}

    dp = cell_points(dst_space)  # (M_d, q, 3)
    if dp.shape[1] != sp.shape[1]:
        raise MeshError(f"transfer_cellwise: {sp.shape[1]} points per source cell, {dp.shape[1]} per target cell")
    scale = max(1.0, float(np.abs(sp).max(initial=1.0)))
    dist, which = cKDTree(sp.mean(axis=1)).query(dp.mean(axis=1))
    matched = dist < tol * scale
    cells = np.flatnonzero(matched)
    a = dp[cells]  # (m, q, 3)
    b = sp[which[cells]]
    d2 = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=3)  # (m, q_dst, q_src)
    pick = np.argmin(d2, axis=2)
    gap = np.take_along_axis(d2, pick[:, :, None], axis=2)[:, :, 0]
    n_src = comm.allreduce(
        int(len(np.unique(which[cells[cells < dst_mesh.topology.index_map(3).size_local]]))), op=MPI.SUM
    )
    if n_src != len(sp):
        raise MeshError(f"transfer_cellwise: {n_src} of the {len(sp)} source cells found in the target mesh")
    if len(cells) and gap.max() > tol * scale:
        raise MeshError(
            "transfer_cellwise: the dof points of a cell differ between the meshes (a vertex order permuted "
            "with a non-symmetric quadrature rule); use quadrature_degree <= 8"
        )
    dofs = dst_space.dofmap.list[: len(dp)]
    n_nodes = dst_space.dofmap.index_map.size_local + dst_space.dofmap.index_map.num_ghosts
    out = {}
    for k, v in svals.items():
        arr = np.full((n_nodes, v.shape[2]), np.nan)
        arr[dofs[cells]] = np.take_along_axis(v[which[cells]], pick[:, :, None], axis=1)
        out[k] = arr
    return out, matched


def _rule_at(coords: LaplaceCoordinates, points: np.ndarray, angles, comm: MPI.Comm) -> dict[str, np.ndarray]:
    """The LDRB fields at ``points`` (this rank's), evaluated on the (distributed) source mesh by every rank."""
    everyone = comm.allgather(points)
    allpts = np.concatenate(everyone) if everyone else points
    res = evaluate_fibers(coords, allpts, angles)
    out = {}
    for k in ("e_f", "e_c", "e_l", "e_t"):
        v = res[k]
        ok = np.isfinite(v).all(axis=1)
        total = comm.allreduce(np.where(ok[:, None], v, 0.0), op=MPI.SUM)
        count = comm.allreduce(ok.astype(float), op=MPI.SUM)
        if np.any(count == 0):
            raise MeshError("surface patch fibres: an epicardial point below the layer lies in no cell of the heart")
        out[k] = total / count[:, None]
    start = sum(len(p) for p in everyone[: comm.rank])
    return {k: v[start : start + len(points)] for k, v in out.items()}


def surface_patch_fibers(geometry: Geometry, reference: Microstructure, coords: LaplaceCoordinates) -> Microstructure:
    """The microstructure of a surface-patch heart, cell by cell from its reference heart (module docstring).

    Parameters
    ----------
    geometry
        The merged mesh of :func:`heartpatch.tissue.surgery.add_surface_patch`.
    reference
        :func:`heartpatch.microstructure.compute_fibers` of the heart the patch was added to, in a cell-local
        space ("Q<n>" or "DG0"): the reference heart's own fibres.
    coords
        :func:`heartpatch.microstructure.laplace_coordinates` of that heart (for the layer's epicardial frame).
    """
    space = reference.space
    if space == "P1":
        raise ConfigError(
            "surface_patch_fibers transfers cell-local fibres ('Q<n>', 'DG0'); for 'P1' use "
            "surface_patch_microstructure"
        )
    mesh = geometry.mesh
    V, S = function_spaces(mesh, space)
    values, matched = transfer_cellwise({k: getattr(reference, k) for k in _CELLWISE}, V)
    arrays = gather_mesh(geometry)
    cm = dict(getattr(geometry, "cell_markers", None) or {})
    patch_id = cm.get("PATCH", PATCH)
    x = arrays.points
    epi = myocardial_epicardium(arrays, geometry.markers, patch_id)

    # the layer: the projected epicardial frame at its own points
    pts = cell_points(V)
    layer_cells = np.flatnonzero(~matched)
    lp = pts[layer_cells].reshape(-1, 3)
    proj = project_to_surface(lp, x, epi) if len(lp) else None
    feet = proj.foot if proj is not None else np.zeros((0, 3))
    rule = _rule_at(coords, feet, reference.angles, mesh.comm)
    if len(lp):
        n = proj.interpolate(epi, vertex_normals(x, epi))
        n /= np.linalg.norm(n, axis=1)[:, None]

        frame = patch_layer_frame(rule["e_f"], rule["e_c"], n)
        layer = frame | {"alpha": frame["alpha"][:, None]}
        rows = V.dofmap.list[layer_cells].ravel()
        for k, v in layer.items():
            values[k][rows] = v.reshape(len(rows), -1)
    fields = {}
    for k in _CELLWISE:
        f = dolfinx.fem.Function(S if k == "alpha" else V, name=k)
        if np.isnan(values[k]).any():
            raise MeshError(f"surface_patch_fibers: {k} has points neither in the myocardium nor in the layer")
        f.x.array[:] = values[k].ravel()
        fields[k] = f

    # P1 coordinates: myocardial nodes keep theirs, layer nodes take those of the epicardial point below
    src_points, src_cells = gather_points_and_cells(reference.mesh)
    scale = float(np.ptp(x, axis=0).max())
    dist, src = cKDTree(src_points).query(x)
    native = dist < 1e-9 * scale
    if not np.all(native[epi]):
        raise MeshError("surface_patch_fibers: the fibres do not belong to the heart this patch was built on")
    nodes = np.flatnonzero(~native)
    proj_n = project_to_surface(x[nodes], x, epi) if len(nodes) else None
    P1 = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
    for k in ("transmural", "apex_base", "ventricle"):
        v = nodal_values(getattr(reference, k))
        out = np.zeros(len(x))
        out[native] = v[src[native]]
        if len(nodes):
            full = np.zeros(len(x))
            full[native] = out[native]
            out[nodes] = 1.0 if k == "transmural" else proj_n.interpolate(epi, full)
        f = dolfinx.fem.Function(P1, name=k)
        set_nodal_values(f, out)
        fields[k] = f
    fields["region"] = patch_heart_region(mesh, arrays, src_points, src_cells, reference.region, scale)
    return Microstructure(**fields, angles=reference.angles, space=space, apex=reference.apex)
