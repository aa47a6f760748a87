"""``torchtrack playback SESSION OUT``: overlays, a free-viewpoint animation and kinematics plots of a result.

The paper's motion-playback part, drawn from a result folder written by ``torchtrack track``:

* **Overlays, one per camera.** The input frames with the estimated model's occluding
  contour (the contour nodes of :meth:`~torchtrack.tracker.Tracker.synthesize_appearance`),
  the image contour points ``z`` (:meth:`~torchtrack.tracker.Tracker.observe`) and the
  forces (a line from each contour point to the projection of the node it is matched to,
  :func:`~torchtrack.matching.match_points`), coloured by body part. Everything is
  re-derived at the *estimated* state of ``joints.csv`` with the tracker's own components
  and settings (the config recorded in ``run.json``); the parts' camera choices are those
  the tracker made (``run.json``'s per-frame ``"cameras"``), so forces appear only for the
  parts that selected the camera. A panel beside the image lists every part with its
  colour, whether it selected this camera in this frame and how many forces it receives.
* **A free-viewpoint animation** of the subject model: the part meshes posed by
  ``links.csv``, seen from a virtual camera orbiting the subject (or from a fixed
  azimuth/elevation), painted as flat-shaded triangles in far-to-near order over a floor
  grid at z = 0, with the ground-truth skeleton drawn over them when the session has
  ``ground_truth/links.csv``.
* **Kinematics plots** of chosen links (default: the landmark links, leaves on fixed
  joints such as fingertips and the chin): position, velocity and acceleration against
  time (``links.csv``, ``kinematics.csv``) and the path in three planes, with the ground
  truth dashed where present.

Layout, under ``OUT/playback/``::

    overlay_<cam>.mp4             overlay_<cam>_<frame:06d>.png
    model.mp4                     model_<frame:06d>.png
    kinematics_<link>.png

Every file is written to a temporary name and renamed, so nothing half-written ever
appears under a final name; existing files are replaced only with ``overwrite``.

The package's modules: ``inputs.py`` (the checked result), ``overlay.py``, ``model_view.py``,
``kinematics.py``, ``style.py`` (colours and font) and ``render.py`` (:func:`render_playback`
and the command).
"""

from torchtrack.playback.inputs import PlaybackInputs, landmark_links, load_playback
from torchtrack.playback.kinematics import LinkSeries, kinematics_figure, kinematics_series, read_kinematics_csv
from torchtrack.playback.model_view import ModelRenderer
from torchtrack.playback.overlay import CameraOverlay, OverlayRenderer, draw_overlay, overlay_size
from torchtrack.playback.render import PlaybackReport, add_arguments, render_playback, run_from_args
from torchtrack.playback.style import PART_COLOURS, force_colour, part_colour

__all__ = [
    "PART_COLOURS",
    "PlaybackInputs",
    "CameraOverlay",
    "LinkSeries",
    "PlaybackReport",
    "OverlayRenderer",
    "ModelRenderer",
    "part_colour",
    "force_colour",
    "load_playback",
    "landmark_links",
    "read_kinematics_csv",
    "kinematics_series",
    "kinematics_figure",
    "draw_overlay",
    "overlay_size",
    "render_playback",
    "add_arguments",
    "run_from_args",
]
