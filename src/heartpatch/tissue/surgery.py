"""Mesh surgery for the infarct study: chronic thinning and the epicardial patch layer (SPEC 4, 5).

* **chronic thinning** (SPEC 4): :func:`thin_infarct` moves the LV endocardium towards the epicardium by
  ``fraction`` x local wall thickness in the core, C1 (cosine) tapered to zero through the border zone, and
  extends the motion harmonically into the wall;
* **the surface patch** (SPEC 5): :func:`add_surface_patch` extrudes the epicardial triangles inside the
  patch radius along the outward normal into a lens-shaped layer (cell tag PATCH = 2) that shares its nodes
  with the epicardium, and :func:`surface_patch_microstructure` gives the merged mesh its fibres (the local
  epicardial fibre direction in the layer).

The mesh is handled as global numpy arrays (:class:`~heartpatch.tissue.wall.MeshArrays`, gathered on every
rank); new meshes are built serially on rank 0 and distributed by ``dolfinx.mesh.create_mesh``
(:func:`build_mesh`, :func:`derived_geometry`). Lengths in mm.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

import numpy as np

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import basix.ufl
import dolfinx
import ufl
from dolfinx.graph import adjacencylist
from dolfinx.io import distribute_entity_data
from mpi4py import MPI
from scipy.spatial import cKDTree

from heartpatch.config import InfarctSpec
from heartpatch.errors import ConfigError, MeshError
from heartpatch.fields import cell_values, nodal_values, set_cell_values, set_nodal_values
from heartpatch.geometry import Geometry, check_tetrahedra
from heartpatch.meshkit import (
    face_keys,
    gather_points_and_cells,
    geodesic_distance,
    project_to_surface,
    signed_volumes,
    vertex_normals,
)
from heartpatch.microstructure import REGION_LV, Microstructure, function_spaces
from heartpatch.tissue.wall import (
    MYOCARDIUM,
    PATCH,
    MeshArrays,
    check_inside_heart,
    default_infarct_centre,
    gather_mesh,
    locate_on_lv_wall,
    myocardial_epicardium,
    patch_layer_frame,
    require_facet_tags,
    wall_distance,
)


# ==============================================================================================================
# New meshes from arrays
# ==============================================================================================================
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
        geometry,
        mesh=mesh,
        facet_tags=facet_tags,
        cell_tags=cell_tags,
        parameters=parameters,
        mesh_hash=mesh_hash,
        **changes,
    )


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
    infarct : heartpatch.config.InfarctSpec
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
    settings = {
        "fraction": fraction,
        "centre": [float(c) for c in centre],
        "core_radius": infarct.core_radius,
        "border_radius": infarct.border_radius,
        "distance": infarct.distance,
    }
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
    tets = np.concatenate(
        [
            np.stack([a0, b0, c0, c1], axis=1),
            np.stack([a0, b0, c1, b1], axis=1),
            np.stack([a0, b1, c1, a1], axis=1),
        ]
    )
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
        raise ConfigError(
            f"patch.radius = {radius:g} mm reaches the base (valve plane); move the patch centre "
            "towards the apex or reduce the radius"
        )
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
        stack[v, 1 : nv + 1] = ids
        stack[v, nv + 1 :] = ids[-1]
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
    buried = np.isin(face_keys(arrays.facets, n), face_keys(extruded, n)) & (arrays.facet_values == epi_id)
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
    settings = {
        "centre": [float(c) for c in centre],
        "thickness": thickness,
        "radius": radius,
        "layers": layers,
        "min_height": min_height,
    }
    return derived_geometry(geometry, merged, "surface_patch", settings, cell_markers=cell_markers, landmarks=landmarks)


def patch_volume(geometry: Geometry) -> float:
    """Volume [mm^3] of the cells tagged PATCH."""
    a = gather_mesh(geometry)
    sel = a.cell_values == (getattr(geometry, "cell_markers", None) or {}).get("PATCH", PATCH)
    return float(np.sum(np.abs(signed_volumes(a.points, a.cells[sel]))))


def patch_heart_region(mesh, arrays, src_points, src_cells, src_region, scale: float) -> dolfinx.fem.Function:
    """The DG0 region of a merged patch mesh: each myocardial cell keeps the region of the source cell with the
    same centroid (to ``1e-9 * scale``), the layer's cells are LV free wall (SPEC 5)."""
    centroids = arrays.points[arrays.cells].mean(axis=1)
    dc, sc = cKDTree(src_points[src_cells].mean(axis=1)).query(centroids)
    region = np.where(dc < 1e-9 * scale, cell_values(src_region)[sc], float(REGION_LV))
    f = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, ("DG", 0)), name="region")
    set_cell_values(f, region)
    return f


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

        layer_values = patch_layer_frame(
            proj.interpolate(epi, values["e_f"]), proj.interpolate(epi, values["e_c"]), n
        ) | {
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
    fields["region"] = patch_heart_region(mesh, arrays, src_points, src_cells, microstructure.region, scale)
    return Microstructure(**fields, angles=microstructure.angles, space="P1", apex=microstructure.apex)
