"""torchtrack: model-based 3D human motion capture from multi-camera occluding contours."""

from torchtrack.errors import TorchtrackError

__version__ = "0.1.0"

__all__ = ["TorchtrackError", "__version__"]
