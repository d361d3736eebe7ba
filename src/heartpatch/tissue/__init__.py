"""Tissue composition of a heart variant: infarct, border zone, patches and the mesh surgery they need (SPEC 4, 5).

The package's public interface; the parts live in

* :mod:`~heartpatch.tissue.regions`: the coefficient fields (:class:`Tissue`, :func:`build_tissue`), the
  fibrosis profile, the rotated patch fibre frame, region and tissue volumes;
* :mod:`~heartpatch.tissue.wall`: the mesh as global arrays (:class:`MeshArrays`), the infarct centre on the
  LV wall (:class:`WallPoint`) and the distance along the wall;
* :mod:`~heartpatch.tissue.surgery`: chronic thinning (:func:`thin_infarct`) and the surface patch layer
  (:func:`add_surface_patch`, :func:`surface_patch_microstructure`);
* :mod:`~heartpatch.tissue.transfer`: the surface-patch heart's fibres cell by cell from its reference heart
  (:func:`surface_patch_fibers`);
* :mod:`~heartpatch.tissue.reference_volumes`: exact volumes on the spheroidal LV, for verification.

The ``[infarct]`` / ``[patch]`` schemas are :class:`heartpatch.config.InfarctSpec` / ``PatchSpec``.
"""

from heartpatch.tissue.reference_volumes import (
    GeodesicDiscRule,
    flat_lens_volume,
    geodesic_disc_rule,
    reference_capsule_volumes,
    reference_infarct_volumes,
    reference_lens_volume,
    reference_thinning_volume,
)
from heartpatch.tissue.regions import (
    BORDER_ZONE,
    CORE,
    HEALTHY,
    PATCH_REGION,
    REGION_NAMES,
    Tissue,
    build_tissue,
    fibrosis_profile,
    fibrotic_scalings,
    geometry_source,
    patch_replacement,
    region_volumes,
    rotated_frame,
    tissue_volumes,
)
from heartpatch.tissue.surgery import (
    add_surface_patch,
    build_mesh,
    cosine_taper,
    derived_geometry,
    harmonic_extension,
    lens_thickness,
    patch_volume,
    surface_patch_microstructure,
    thin_infarct,
)
from heartpatch.tissue.transfer import cell_points, surface_patch_fibers, transfer_cellwise
from heartpatch.tissue.wall import (
    MAX_CENTRE_OFFSET,
    MYOCARDIUM,
    PATCH,
    MeshArrays,
    WallPoint,
    check_inside_heart,
    default_infarct_centre,
    gather_mesh,
    locate_on_lv_wall,
    myocardial_epicardium,
    require_facet_tags,
    wall_distance,
)

__all__ = [
    "BORDER_ZONE",
    "CORE",
    "HEALTHY",
    "MAX_CENTRE_OFFSET",
    "MYOCARDIUM",
    "PATCH",
    "PATCH_REGION",
    "REGION_NAMES",
    "GeodesicDiscRule",
    "MeshArrays",
    "Tissue",
    "WallPoint",
    "add_surface_patch",
    "build_mesh",
    "build_tissue",
    "check_inside_heart",
    "cosine_taper",
    "default_infarct_centre",
    "derived_geometry",
    "fibrosis_profile",
    "fibrotic_scalings",
    "flat_lens_volume",
    "gather_mesh",
    "geodesic_disc_rule",
    "geometry_source",
    "harmonic_extension",
    "lens_thickness",
    "locate_on_lv_wall",
    "myocardial_epicardium",
    "patch_replacement",
    "patch_volume",
    "reference_capsule_volumes",
    "reference_infarct_volumes",
    "reference_lens_volume",
    "reference_thinning_volume",
    "region_volumes",
    "require_facet_tags",
    "rotated_frame",
    "cell_points",
    "surface_patch_fibers",
    "surface_patch_microstructure",
    "thin_infarct",
    "transfer_cellwise",
    "tissue_volumes",
    "wall_distance",
]
