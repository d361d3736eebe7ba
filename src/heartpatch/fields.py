"""dolfinx Function values <-> global arrays per node or per cell (the gathered numbering of
:func:`heartpatch.meshkit.gather_points_and_cells`).

Generic plumbing for fields computed with numpy on the gathered mesh (the tissue fields, the surface-patch
fibres, rendering): set a degree-1 Lagrange (P1/DG1) or DG0 Function from values per global node, per
(global cell, local vertex) or per global cell, and read P1/DG0 values back on every rank.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import basix
import dolfinx

from heartpatch.meshkit import global_node_numbers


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
    out[dofs.ravel()] = global_node_numbers(mesh)[nodes.ravel()]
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
