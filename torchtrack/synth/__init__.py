"""Synthetic sessions with ground truth: motion protocols, camera rigs and an independent renderer."""

from torchtrack.synth.protocols import PROTOCOLS, Motion, make_motion
from torchtrack.synth.render import PinholeCamera, Renderer, RenderSettings, cameras_from_rig, deform_mesh
from torchtrack.synth.rigs import RIGS, make_rig

__all__ = [
    "synthesize",
    "PROTOCOLS",
    "Motion",
    "make_motion",
    "RIGS",
    "make_rig",
    "PinholeCamera",
    "Renderer",
    "RenderSettings",
    "cameras_from_rig",
    "deform_mesh",
]


def __getattr__(name: str):
    # lazy, so that ``python -m torchtrack.synth.generate`` does not import the module twice
    if name == "synthesize":
        from torchtrack.synth.generate import synthesize

        return synthesize
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
