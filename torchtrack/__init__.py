"""torchtrack: model-based 3D human motion capture from multi-camera occluding contours."""

from torchtrack.errors import TorchtrackError

#: The release; pyproject.toml reads it from here, ``torchtrack --version`` prints it.
__version__ = "0.2.0"

__all__ = ["TorchtrackError", "__version__"]
