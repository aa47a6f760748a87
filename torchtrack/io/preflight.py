"""What tracking needs of a session beyond its files: checked alike by ``validate`` and ``track``."""

from __future__ import annotations

from torchtrack.errors import ModelError

__all__ = ["check_trackable"]


def check_trackable(session, model) -> None:
    """Refuse a session that opens but cannot be tracked.

    Args:
        session: an opened :class:`~torchtrack.io.session.Session`.
        model: its :class:`~torchtrack.model.BodyModel`.

    Raises:
        ModelError: the model has no part with visual geometry, or its parts have no surface node
            (there is nothing to project and match).
    """
    if not model.part_names:
        raise ModelError(
            session.urdf_path,
            "the model has no link with <visual> geometry: there is no part to track "
            "(landmark links without visuals need a visual parent)",
        )
    if int(model.nodes_local.shape[0]) == 0:
        raise ModelError(session.urdf_path, "the model's visual geometry yields no surface node to track")
