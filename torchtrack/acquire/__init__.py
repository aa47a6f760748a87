"""The modelling phase: the subject's model estimated from the cameras (``torchtrack acquire``).

:mod:`~torchtrack.acquire.shape` holds the shape space (segment lengths and girth profiles per
part) and writes a fitted model; :mod:`~torchtrack.acquire.fit` fits shape and poses to the
observed outlines of many frames at once; :mod:`~torchtrack.acquire.run` is the command.
"""

from torchtrack.acquire.fit import FitResult, FitSettings, fit_shape, signed_outline_distance
from torchtrack.acquire.run import acquire, add_arguments, observed_outlines, run_from_args, select_frames
from torchtrack.acquire.shape import ShapeSpace, part_dimensions, shape_space, template_offset, write_model

__all__ = [
    "acquire",
    "fit_shape",
    "FitSettings",
    "FitResult",
    "observed_outlines",
    "select_frames",
    "signed_outline_distance",
    "ShapeSpace",
    "shape_space",
    "part_dimensions",
    "template_offset",
    "write_model",
    "add_arguments",
    "run_from_args",
]
