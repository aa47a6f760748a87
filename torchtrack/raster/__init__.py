"""Rasterisers of the paper's part visibility index: which one runs where.

* :mod:`torchtrack.raster.part_box` runs on the tracker. SelectCameras
  (:class:`~torchtrack.selection.CameraSelector`) takes every part's visibility index in every
  camera from :func:`model_part_box_visibility`, a hard raster on a lattice over each part's
  projected box, without gradient, under every ``[selection] method``. It is the tracker's
  only visibility index.
* :mod:`torchtrack.raster.soft` is the differentiable soft rasteriser
  (:func:`soft_visibility`, :func:`model_soft_visibility`, and the soft silhouette
  :func:`soft_coverage`, :func:`model_soft_coverage`). It is not on the tracker's path; it runs
  where its gradient serves: the gradient refinement of the pose search's result
  (:mod:`torchtrack.search.refine`, ``[search] refine_steps``).
* :mod:`torchtrack.raster.meshes` holds what both take and return: the posed part meshes and
  :class:`VisibilityResult`.

The index (the paper's section "Part Visibility Criterion"): the area of part ``i``'s visible
projection in camera ``k`` divided by its projected area when occlusions are ignored; a part
counts as visible when ``VI >= 0.2``.
"""

from torchtrack.raster.meshes import PartMeshes, VisibilityResult, part_meshes_tensors, posed_vertices
from torchtrack.raster.part_box import model_part_box_visibility, part_box_visibility
from torchtrack.raster.soft import (
    SoftRasterSettings,
    model_soft_coverage,
    model_soft_visibility,
    soft_coverage,
    soft_visibility,
    triangle_signed_distance,
)

__all__ = [
    "VisibilityResult",
    "PartMeshes",
    "part_meshes_tensors",
    "posed_vertices",
    "part_box_visibility",
    "model_part_box_visibility",
    "SoftRasterSettings",
    "soft_visibility",
    "model_soft_visibility",
    "soft_coverage",
    "model_soft_coverage",
    "triangle_signed_distance",
]
