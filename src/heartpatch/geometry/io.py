"""Heart geometries on disk: XDMF + JSON geometry directories, user meshes (gmsh, XDMF, VTU), gmsh -> dolfinx.

:func:`write_geometry` / :func:`read_geometry` store a :class:`~heartpatch.geometry.model.Geometry` as
``mesh.xdmf`` (mesh, facet tags, cell tags) and ``geometry.json`` (kind, parameters, markers, hash,
landmarks). :func:`load_mesh` reads and validates a user's tagged tetrahedral mesh and finds its landmarks
from the tagged surfaces (:func:`landmarks_from_surfaces`). The gmsh helpers (:func:`gmsh_session`,
:func:`cell_partitioner`, :func:`raise_on_all_ranks`) are shared with the idealized-mesh generator.
"""

from __future__ import annotations

import heartpatch  # noqa: F401  (orders MPI before petsc4py/dolfinx)

import contextlib
import json
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import basix.ufl
import dolfinx
import dolfinx.graph
import dolfinx.io
import dolfinx.io.gmsh
import dolfinx.mesh
import numpy as np
import ufl
from mpi4py import MPI

from heartpatch.errors import ConfigError, HeartpatchError, MeshError
from heartpatch.geometry.checks import surface_triangles, validate_mesh
from heartpatch.geometry.model import CELL_MARKERS, MARKERS, Geometry, file_hash
from heartpatch.meshkit import triangle_area_normals

MESH_FILE = "mesh.xdmf"
METADATA_FILE = "geometry.json"


# ----------------------------------------------------------------------------------------------------------
# gmsh and dolfinx plumbing (shared with the idealized generator)
# ----------------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def gmsh_session(name: str):
    """A gmsh model with pinned, deterministic options; gmsh is finalized afterwards if we initialized it."""
    import gmsh

    own = not gmsh.isInitialized()
    if own:
        gmsh.initialize(readConfigFiles=False, interruptible=False)
    gmsh.model.add(name)
    for option, value in {
        "General.Terminal": 0,
        "General.NumThreads": 1,
        "Geometry.OCCParallel": 0,
        "Mesh.MaxNumThreads1D": 1,
        "Mesh.MaxNumThreads2D": 1,
        "Mesh.MaxNumThreads3D": 1,
        "Mesh.RandomSeed": 1,
    }.items():
        gmsh.option.setNumber(option, value)
    try:
        yield gmsh
    finally:
        if own:
            gmsh.finalize()
        else:
            gmsh.model.remove()


def cell_partitioner():
    """The partitioner of every heartpatch mesh: ghost cells across shared facets (at most 2 cells a facet)."""
    return dolfinx.mesh.create_cell_partitioner(dolfinx.mesh.GhostMode.shared_facet, 2)


def raise_on_all_ranks(comm: MPI.Comm, error: tuple[str, str] | None) -> None:
    """Re-raise on every rank an error that happened on rank 0."""
    error = comm.bcast(error, root=0)
    if error is not None:
        cls = {"ConfigError": ConfigError, "MissingTagError": MeshError}.get(error[0], MeshError)
        raise cls(error[1])


def name_mesh_and_tags(mesh, facet_tags, cell_tags) -> None:
    """The names the XDMF files use: "mesh", "facet_tags", "cell_tags"."""
    mesh.name = "mesh"
    facet_tags.name = "facet_tags"
    cell_tags.name = "cell_tags"


# ----------------------------------------------------------------------------------------------------------
# Writing and reading (XDMF + JSON)
# ----------------------------------------------------------------------------------------------------------


def write_geometry(geometry: Geometry, directory: str | Path) -> Path:
    """Write ``mesh.xdmf`` (mesh, facet tags, cell tags; opens in ParaView) and ``geometry.json`` to a directory.

    The JSON holds kind, parameters, markers, cell markers, hash and landmarks. Returns the directory.
    """
    directory = Path(directory)
    mesh = geometry.mesh
    comm = mesh.comm
    if comm.rank == 0:
        directory.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    name_mesh_and_tags(mesh, geometry.facet_tags, geometry.cell_tags)
    mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
    xpath = "/Xdmf/Domain/Grid[@Name='mesh']/Geometry"
    with dolfinx.io.XDMFFile(comm, str(directory / MESH_FILE), "w") as xdmf:
        xdmf.write_mesh(mesh)
        xdmf.write_meshtags(geometry.facet_tags, mesh.geometry, geometry_xpath=xpath)
        xdmf.write_meshtags(geometry.cell_tags, mesh.geometry, geometry_xpath=xpath)
    num_cells = mesh.topology.index_map(mesh.topology.dim).size_global
    num_vertices = mesh.topology.index_map(0).size_global
    if comm.rank == 0:
        meta = {
            "format": "heartpatch-geometry",
            "version": 1,
            "kind": geometry.kind,
            "parameters": geometry.parameters,
            "markers": geometry.markers,
            "cell_markers": geometry.cell_markers,
            "mesh_hash": geometry.mesh_hash,
            "landmarks": geometry.landmarks,
            "mesh_file": MESH_FILE,
            "num_cells": num_cells,
            "num_vertices": num_vertices,
        }
        (directory / METADATA_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    comm.barrier()
    return directory


def read_geometry(directory: str | Path, comm: MPI.Comm = MPI.COMM_WORLD) -> Geometry:
    """Read a geometry written by :func:`write_geometry`."""
    directory = Path(directory)
    meta, error = None, None
    if comm.rank == 0:
        try:
            meta = json.loads((directory / METADATA_FILE).read_text())
            if not (directory / meta["mesh_file"]).is_file():
                error = f"{directory}: {meta['mesh_file']} is missing"
        except (OSError, ValueError, KeyError) as exc:
            error = f"{directory} is not a heartpatch geometry directory ({exc})"
    meta, error = comm.bcast((meta, error), root=0)
    if error:
        raise MeshError(error)
    with dolfinx.io.XDMFFile(comm, str(directory / meta["mesh_file"]), "r") as xdmf:
        mesh = xdmf.read_mesh(ghost_mode=dolfinx.mesh.GhostMode.shared_facet, name="mesh")
        mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
        facet_tags = xdmf.read_meshtags(mesh, name="facet_tags")
        cell_tags = xdmf.read_meshtags(mesh, name="cell_tags")
    name_mesh_and_tags(mesh, facet_tags, cell_tags)
    return Geometry(
        mesh,
        facet_tags,
        cell_tags,
        markers={k: int(v) for k, v in meta["markers"].items()},
        kind=meta["kind"],
        parameters=meta["parameters"],
        mesh_hash=meta["mesh_hash"],
        landmarks=meta["landmarks"],
        cell_markers={k: int(v) for k, v in meta.get("cell_markers", CELL_MARKERS).items()},
    )


# ----------------------------------------------------------------------------------------------------------
# User meshes
# ----------------------------------------------------------------------------------------------------------

_FACET_ARRAYS = ("gmsh:physical", "medit:ref", "facet_tags", "markers", "tags", "boundary", "cell_tags")


def load_mesh(
    path: str | Path,
    markers: Mapping[str, int | str] | None = None,
    comm: MPI.Comm = MPI.COMM_WORLD,
    *,
    facet_array: str | None = None,
) -> Geometry:
    """Read a user's tetrahedral heart mesh with surface tags and validate it.

    Parameters
    ----------
    path : path
        gmsh ``.msh`` (physical surface groups), ``.xdmf`` (mesh + facet-tag grid in one file, e.g. written
        by dolfinx), ``.vtu`` / ``.vtk`` (meshio; triangle cells carry the facet tags in a cell-data array),
        or a directory written by :func:`write_geometry`.
    markers : dict, optional
        Surface name -> the tag value (int) or physical-group name (str) used in the file, e.g.
        ``{"LV_ENDO": 10, "EPI": 30, "BASE": 40}``. Default: the names stored in the file (gmsh physical
        names, meshio field data) or in a sibling ``<stem>.json`` / ``geometry.json`` with a ``"markers"``
        entry. Names are normalized to upper case with underscores.
    facet_array : str, optional
        meshio formats: the cell-data array holding the facet tags (default: the first of
        ``gmsh:physical``, ``medit:ref``, ``facet_tags``, ``markers``, ``tags``, ...).

    Returns
    -------
    Geometry
        ``kind = "user"``; the fixed names get their standard values (LV_ENDO = 1, RV_ENDO = 2, EPI = 3,
        BASE = 4), other names values from 5 on; facets with unnamed tags are dropped.

    Raises
    ------
    MeshError
        Unreadable file, non-tetrahedral or quadratic cells, inverted or degenerate tetrahedra (with their
        count), or no usable surface tags.
    """
    path = Path(path)
    if path.is_dir():
        if (path / METADATA_FILE).is_file():
            return read_geometry(path, comm)
        raise MeshError(f"{path} is a directory without {METADATA_FILE}")
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}")
    source = f"mesh '{path}'"
    suffix = path.suffix.lower()
    if suffix == ".msh":
        mesh, facet_tags, cell_tags, names, cell_names = _read_msh(path, comm)
    elif suffix == ".xdmf":
        mesh, facet_tags, cell_tags, names, cell_names = _read_xdmf(path, comm)
    elif suffix in (".vtu", ".vtk"):
        mesh, facet_tags, cell_tags, names, cell_names = _read_meshio(path, comm, facet_array)
    else:
        raise MeshError(f"{source}: unsupported format '{suffix}'; use .msh, .xdmf or .vtu")
    validate_mesh(mesh, source)
    if not names and markers is None:
        names = _sibling_markers(path)
    facet_tags, new_markers = _relabel(mesh, facet_tags, _marker_map(names, markers, facet_tags, mesh, source))
    name_mesh_and_tags(mesh, facet_tags, cell_tags)
    digest = comm.bcast(file_hash(path) if comm.rank == 0 else None, root=0)
    geometry = Geometry(
        mesh,
        facet_tags,
        cell_tags,
        new_markers,
        "user",
        parameters={"path": str(path.resolve()), "format": suffix.lstrip(".")},
        mesh_hash=digest,
        landmarks={},
        cell_markers=cell_names or dict(CELL_MARKERS),
    )
    geometry.landmarks = landmarks_from_surfaces(geometry)
    return geometry


def _normalize(name: str) -> str:
    return name.strip().upper().replace(" ", "_").replace("-", "_")


def _sibling_markers(path: Path) -> dict[str, int]:
    """Surface names from ``<stem>.json`` or ``geometry.json`` next to the mesh (a ``"markers"`` entry)."""
    for candidate in (path.with_suffix(".json"), path.parent / METADATA_FILE):
        if candidate.is_file():
            try:
                data = json.loads(candidate.read_text())
            except ValueError as exc:
                raise MeshError(f"{candidate}: not valid JSON ({exc})") from None
            if isinstance(data, dict) and isinstance(data.get("markers"), dict):
                return {str(k): int(v) for k, v in data["markers"].items()}
    return {}


def _marker_map(names: dict[str, int], markers, facet_tags, mesh, source: str) -> dict[str, int]:
    """Name -> tag value in the file, from the user's ``markers`` or the names found in the file."""
    present = np.unique(np.concatenate(mesh.comm.allgather(np.unique(facet_tags.values)))).tolist()
    if markers is None:
        if not names:
            raise MeshError(
                f"{source}: its facet tags {present} have no names; pass markers, e.g. "
                "{'LV_ENDO': 1, 'RV_ENDO': 2, 'EPI': 3, 'BASE': 4} (geometry.markers in a case file)"
            )
        return {_normalize(k): int(v) for k, v in names.items()}
    by_name = {_normalize(k): int(v) for k, v in names.items()}
    result = {}
    for name, ref in markers.items():
        if isinstance(ref, str):
            if _normalize(ref) not in by_name:
                raise MeshError(
                    f"{source}: markers['{name}'] = '{ref}' is not a surface name in the file "
                    f"(names: {sorted(by_name) or 'none'})"
                )
            ref = by_name[_normalize(ref)]
        if int(ref) not in present:
            raise MeshError(f"{source}: markers['{name}'] = {ref} but no facet has that tag (tags: {present})")
        result[_normalize(name)] = int(ref)
    return result


def _relabel(mesh, facet_tags, file_values: dict[str, int]) -> tuple[dolfinx.mesh.MeshTags, dict[str, int]]:
    """New facet tags with the standard values for the fixed names (others from 5 on); unnamed facets dropped."""
    extra = iter(range(max(MARKERS.values()) + 1, 10**6))
    ordered = sorted(file_values, key=lambda n: (n not in MARKERS, n))
    new_value = {name: MARKERS.get(name) or next(extra) for name in ordered}
    indices, values, markers = [], [], {}
    for name, old in file_values.items():
        sel = facet_tags.indices[facet_tags.values == old]
        if mesh.comm.allreduce(sel.size, op=MPI.SUM) == 0:
            continue
        indices.append(sel)
        values.append(np.full(sel.size, new_value[name], dtype=np.int32))
        markers[name] = new_value[name]
    if not markers:
        raise MeshError("the mesh has no tagged surface facets")
    idx = np.concatenate(indices).astype(np.int32)
    val = np.concatenate(values)
    if np.unique(idx).size != idx.size:
        raise MeshError(f"two surface names share a tag value: {file_values}")
    order = np.argsort(idx)
    tags = dolfinx.mesh.meshtags(mesh, mesh.topology.dim - 1, idx[order], val[order])
    return tags, dict(sorted(markers.items(), key=lambda kv: kv[1]))


def _read_msh(path: Path, comm: MPI.Comm):
    """A gmsh .msh via gmsh on rank 0 and ``model_to_mesh``; names from the 2D/3D physical groups."""
    import gmsh

    names, cell_names, error = {}, {}, None
    session = gmsh_session("heartpatch-user") if comm.rank == 0 else contextlib.nullcontext()
    with session:
        if comm.rank == 0:
            try:
                gmsh.merge(str(path))
                types = gmsh.model.mesh.getElementTypes(3)
                kinds = [gmsh.model.mesh.getElementProperties(t)[0] for t in types]
                if len(types) == 0:
                    error = ("MeshError", f"mesh '{path}' has no 3D elements")
                elif list(types) != [4]:
                    error = ("MeshError", f"mesh '{path}': only linear tetrahedra are supported, found {kinds}")
                else:
                    if not gmsh.model.getPhysicalGroups(3):
                        gmsh.model.addPhysicalGroup(3, [t for _, t in gmsh.model.getEntities(3)], 1, "MYOCARDIUM")
                    for dim, target in ((2, names), (3, cell_names)):
                        for _, tag in gmsh.model.getPhysicalGroups(dim):
                            if name := gmsh.model.getPhysicalName(dim, tag):
                                target[name] = tag
                    if not gmsh.model.getPhysicalGroups(2):
                        error = ("MeshError", f"mesh '{path}' has no physical surface groups (facet tags)")
            except Exception as exc:
                error = ("MeshError", f"cannot read mesh '{path}': {exc}")
        raise_on_all_ranks(comm, error)
        try:
            data = dolfinx.io.gmsh.model_to_mesh(gmsh.model, comm, 0, gdim=3, partitioner=cell_partitioner())
        except RuntimeError as exc:
            raise MeshError(f"mesh '{path}': {exc}") from None
    names, cell_names = comm.bcast((names, cell_names), root=0)
    return data.mesh, data.facet_tags, data.cell_tags, names, cell_names


def _xdmf_grids(path: Path) -> list[tuple[str, str, bool]]:
    """(name, topology type, has attribute) of every uniform grid in an XDMF file."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise MeshError(f"cannot read XDMF '{path}': {exc}") from None
    grids = []
    for grid in root.iter("Grid"):
        topology = grid.find("Topology")
        if topology is None:
            continue
        kind = topology.get("TopologyType") or topology.get("Type") or ""
        grids.append((grid.get("Name", ""), kind.lower(), grid.find("Attribute") is not None))
    return grids


def _read_xdmf(path: Path, comm: MPI.Comm):
    """An XDMF file with a tetrahedral mesh grid and a triangle grid of facet tags (optionally cell tags)."""
    grids = _xdmf_grids(path)
    volume = [g for g in grids if g[1] not in ("triangle", "polyline", "polyvertex", "quadrilateral")]
    if not volume:
        raise MeshError(f"mesh '{path}' has no volume grid")
    if any(not g[1].startswith("tetrahedron") for g in volume):
        raise MeshError(f"mesh '{path}': only tetrahedral meshes are supported (grids: {volume})")
    mesh_grid = next((g for g in volume if not g[2]), volume[0])[0]
    facet_grid = next((g[0] for g in grids if g[1] == "triangle" and g[2]), None)
    cell_grid = next((g[0] for g in volume if g[2] and g[0] != mesh_grid), None)
    if facet_grid is None:
        raise MeshError(f"mesh '{path}' has no facet tags (a triangle grid with an attribute)")
    try:
        with dolfinx.io.XDMFFile(comm, str(path), "r") as xdmf:
            mesh = xdmf.read_mesh(ghost_mode=dolfinx.mesh.GhostMode.shared_facet, name=mesh_grid)
            mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
            facet_tags = xdmf.read_meshtags(mesh, name=facet_grid)
            cell_tags = xdmf.read_meshtags(mesh, name=cell_grid) if cell_grid else None
    except RuntimeError as exc:
        raise MeshError(f"cannot read XDMF '{path}': {exc}") from None
    if cell_tags is None:
        cells = np.arange(mesh.topology.index_map(3).size_local + mesh.topology.index_map(3).num_ghosts, dtype=np.int32)
        cell_tags = dolfinx.mesh.meshtags(mesh, 3, cells, CELL_MARKERS["MYOCARDIUM"])
    return mesh, facet_tags, cell_tags, {}, {}


def _read_meshio(path: Path, comm: MPI.Comm, facet_array: str | None):
    """VTU/VTK through meshio on rank 0: tetra cells, triangle cells with a facet-tag cell-data array."""
    payload, error = None, None
    if comm.rank == 0:
        try:
            payload = _meshio_arrays(path, facet_array)
        except HeartpatchError as exc:
            error = ("MeshError", str(exc))
        except Exception as exc:
            error = ("MeshError", f"cannot read mesh '{path}': {exc}")
    raise_on_all_ranks(comm, error)
    if comm.rank == 0:
        points, tets, tet_values, tris, tri_values, names = payload
    else:
        points, tets = np.zeros((0, 3)), np.zeros((0, 4), dtype=np.int64)
        tet_values, tris, tri_values = np.zeros(0, np.int32), np.zeros((0, 3), np.int64), np.zeros(0, np.int32)
        names = None
    names = comm.bcast(names, root=0)
    domain = ufl.Mesh(basix.ufl.element("Lagrange", "tetrahedron", 1, shape=(3,)))
    mesh = dolfinx.mesh.create_mesh(comm, tets, domain, points, partitioner=cell_partitioner())
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    tags = []
    for dim, entities, values in ((tdim - 1, tris, tri_values), (tdim, tets, tet_values)):
        local, local_values = dolfinx.io.distribute_entity_data(mesh, dim, entities, values.astype(np.int32))
        adj = dolfinx.graph.adjacencylist(local)
        tags.append(dolfinx.mesh.meshtags_from_entities(mesh, dim, adj, local_values.astype(np.int32)))
    return mesh, tags[0], tags[1], names, {}


def _meshio_arrays(path: Path, facet_array: str | None):
    """Points, tetrahedra (+ values), triangles (+ facet tags) and names from a meshio-readable file."""
    import meshio

    m = meshio.read(path)
    kinds = {block.type for block in m.cells}
    solid = kinds & {"tetra10", "hexahedron", "hexahedron20", "wedge", "pyramid", "hexahedron27"}
    if solid or "tetra" not in kinds:
        raise MeshError(f"mesh '{path}': only linear tetrahedra ('tetra') are supported, found {sorted(kinds)}")
    arrays = [facet_array] if facet_array else [a for a in _FACET_ARRAYS if a in m.cell_data]
    if facet_array and facet_array not in m.cell_data:
        raise MeshError(f"mesh '{path}' has no cell-data array '{facet_array}' (arrays: {sorted(m.cell_data)})")
    tets, tet_values, tris, tri_values = [], [], [], []
    name = next((a for a in arrays if any(b.type == "triangle" for b in m.cells)), None)
    for i, block in enumerate(m.cells):
        data = np.asarray(m.cell_data[name][i]).reshape(-1) if name else None
        if block.type == "tetra":
            tets.append(block.data)
            tet_values.append(data if data is not None else np.full(len(block.data), 1))
        elif block.type == "triangle" and data is not None:
            tris.append(block.data)
            tri_values.append(data)
    if not tris:
        raise MeshError(
            f"mesh '{path}' has no tagged triangle cells (the facet tags); give the cell-data array name "
            f"(arrays present: {sorted(m.cell_data) or 'none'})"
        )
    tets = np.concatenate(tets).astype(np.int64)
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    renumber = np.full(len(m.points), -1, dtype=np.int64)
    renumber[used] = np.arange(used.size)
    tris = renumber[np.concatenate(tris).astype(np.int64)]
    tri_values = np.concatenate(tri_values).astype(np.int32)
    keep = np.all(tris >= 0, axis=1)
    names = {k: int(v[0]) for k, v in m.field_data.items() if len(v) > 1 and int(v[1]) == 2}
    points = np.asarray(m.points[used], dtype=np.float64)[:, :3]
    tet_values = np.concatenate(tet_values).astype(np.int32)
    return points, tets, tet_values, tris[keep], tri_values[keep], names


# ----------------------------------------------------------------------------------------------------------
# Landmarks of user meshes
# ----------------------------------------------------------------------------------------------------------


def _area_centroid(tris: np.ndarray, comm: MPI.Comm) -> tuple[np.ndarray, float]:
    """Area-weighted centroid and total area of triangles distributed over ``comm``."""
    area = np.linalg.norm(triangle_area_normals(tris), axis=1)
    moment = comm.allreduce((area[:, None] * tris.mean(axis=1)).sum(axis=0), op=MPI.SUM)
    total = comm.allreduce(float(area.sum()), op=MPI.SUM)
    return np.asarray(moment) / total, total


def _farthest(points: np.ndarray, origin: np.ndarray, axis: np.ndarray, comm: MPI.Comm) -> np.ndarray:
    """The point with the largest (x - origin) . axis over all ranks."""
    s = (points - origin) @ axis if len(points) else np.array([-np.inf])
    i = int(np.argmax(s))
    best = comm.allgather((float(s[i]), points[i].tolist() if len(points) else None))
    return np.asarray(max(best, key=lambda b: b[0])[1])


def landmarks_from_surfaces(geometry: Geometry) -> dict[str, list[float]]:
    """Landmarks of a tagged mesh of any shape (used for user meshes).

    base_centre: area centroid of BASE; long_axis: unit vector opposite to BASE's outward normal (towards the
    apex); apex / apex_endo: the EPI / LV_ENDO point farthest along the long axis; septum_direction: from the
    LV_ENDO to the RV_ENDO centroid, perpendicular to the long axis; free_wall_direction: its opposite
    (lateral; a user mesh carries no anterior direction); lv_free_wall_mid: the EPI facet centroid at mid
    height closest to the free-wall direction from the LV axis. Only what the present tags allow is given.
    """
    comm = geometry.mesh.comm
    marks: dict[str, list[float]] = {}
    if "BASE" not in geometry.markers:
        return marks
    base = surface_triangles(geometry, "BASE")
    base_centre, base_area = _area_centroid(base, comm)
    normal = np.asarray(comm.allreduce(triangle_area_normals(base).sum(axis=0), op=MPI.SUM))
    long_axis = -normal / np.linalg.norm(normal)
    marks |= {"base_centre": base_centre.tolist(), "long_axis": long_axis.tolist()}
    if "EPI" not in geometry.markers:
        return marks
    epi = surface_triangles(geometry, "EPI")
    apex = _farthest(epi.reshape(-1, 3), base_centre, long_axis, comm)
    marks["apex"] = apex.tolist()
    if "LV_ENDO" not in geometry.markers:
        return marks
    lv_endo = surface_triangles(geometry, "LV_ENDO")
    marks["apex_endo"] = _farthest(lv_endo.reshape(-1, 3), base_centre, long_axis, comm).tolist()
    lv_centre, _ = _area_centroid(lv_endo, comm)
    axis_point = base_centre + ((lv_centre - base_centre) - ((lv_centre - base_centre) @ long_axis) * long_axis)
    marks["base_centre_lv"] = axis_point.tolist()
    if "RV_ENDO" not in geometry.markers:
        return marks
    rv_centre, _ = _area_centroid(surface_triangles(geometry, "RV_ENDO"), comm)
    septum = rv_centre - lv_centre
    septum -= (septum @ long_axis) * long_axis
    septum /= np.linalg.norm(septum)
    free_wall = -septum
    height = (apex - base_centre) @ long_axis
    centres = epi.mean(axis=1) - axis_point
    s = centres @ long_axis
    radial = centres - s[:, None] * long_axis
    cosine = (radial @ free_wall) / np.maximum(np.linalg.norm(radial, axis=1), 1e-12)
    score = -np.abs(s - 0.5 * height) / height + cosine  # mid height, along the free-wall direction
    i = int(np.argmax(score)) if len(score) else -1
    cand = comm.allgather((float(score[i]), (centres[i] + axis_point).tolist()) if i >= 0 else (-np.inf, None))
    marks |= {
        "septum_direction": septum.tolist(),
        "free_wall_direction": free_wall.tolist(),
        "lv_free_wall_mid": max(cand, key=lambda c: c[0])[1],
    }
    return marks
