"""Small gmsh meshes shared by the tests (not a test module)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: the box [0, 10] x [0, 20] x [0, 30] mm
BOX = (10.0, 20.0, 30.0)


def gmsh_box(groups: dict, size: float = 4.0, path: Path | None = None, named: bool = True):
    """A tetrahedral box ``BOX`` with tagged faces, optionally written as gmsh .msh with physical groups.

    ``groups``: ``{name: (tag, axis, value)}``, the faces where coordinate ``axis`` ("x", "y" or "z") equals
    ``value``; with ``named=False`` the physical groups get no names. Returns ``(points, tets, triangles, tags,
    counts)``: the nodes, the tetrahedra and the tagged triangles as node indices, each triangle's tag, and the
    number of triangles per group.
    """
    import gmsh

    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        vol = gmsh.model.occ.addBox(0, 0, 0, *BOX)
        gmsh.model.occ.synchronize()
        faces = {name: [] for name in groups}
        for _, s in gmsh.model.getEntities(2):
            box = np.array(gmsh.model.getBoundingBox(2, s)).reshape(2, 3)
            for name, (_, axis, value) in groups.items():
                if np.allclose(box[:, "xyz".index(axis)], value, atol=1e-5):
                    faces[name].append(s)
        if path is not None:
            for name, (tag, _, _) in groups.items():
                gmsh.model.addPhysicalGroup(2, faces[name], tag, name=name if named else "")
            gmsh.model.addPhysicalGroup(3, [vol], 1)
        gmsh.model.mesh.generate(3)
        if path is not None:
            gmsh.write(str(path))
        tags, coords, _ = gmsh.model.mesh.getNodes()
        order = np.argsort(tags)
        points = coords.reshape(-1, 3)[order]
        index = np.empty(int(tags.max()) + 1, dtype=np.int64)
        index[tags[order].astype(np.int64)] = np.arange(len(tags))
        _, tet_nodes = gmsh.model.mesh.getElementsByType(4)
        tets = index[tet_nodes.astype(np.int64)].reshape(-1, 4)
        tris, values, counts = [], [], {}
        for name, (tag, _, _) in groups.items():
            counts[name] = 0
            for s in faces[name]:
                _, nodes = gmsh.model.mesh.getElementsByType(2, s)
                tris.append(index[nodes.astype(np.int64)].reshape(-1, 3))
                values.append(np.full(len(tris[-1]), tag))
                counts[name] += len(tris[-1])
        return points, tets, np.concatenate(tris), np.concatenate(values), counts
    finally:
        gmsh.finalize()
