"""What tracking needs of a session beyond its files: checked alike by ``validate``, ``track`` and ``batch``."""

from __future__ import annotations

from torchtrack.errors import ModelError

__all__ = ["check_session", "check_trackable"]


def check_session(session) -> None:
    """Refuse an opened session that cannot be tracked, from its description alone (cheap: no model built).

    Raises:
        ModelError: the model has no link with visual geometry: there is no part to project and match.
    """
    if not any(link.visuals for link in session.urdf.links):
        raise ModelError(
            session.urdf_path,
            "the model has no link with <visual> geometry: there is no part to track "
            "(landmark links without visuals need a visual parent)",
        )


def check_trackable(session, model) -> None:
    """:func:`check_session`, and the built model has parts with surface nodes.

    Args:
        session: an opened :class:`~torchtrack.io.session.Session`.
        model: its :class:`~torchtrack.model.BodyModel`.

    Raises:
        ModelError: no visual part, or the parts' geometry yields no surface node.
    """
    check_session(session)
    if not model.part_names or int(model.nodes_local.shape[0]) == 0:
        raise ModelError(session.urdf_path, "the model's visual geometry yields no surface node to track")
