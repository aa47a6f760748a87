"""SelectCameras: which cameras each body part takes its forces from.

The selection is a pluggable step. The built-in policies:

* ``"all"``: every camera for every part;
* ``"visible"``: the cameras from which a part is visible (visibility index at least
  ``min_visibility``), at most ``max_cameras`` of them, the most visible first.
"""

from __future__ import annotations

import torch

__all__ = ["select_cameras"]


def select_cameras(appearance, settings) -> torch.Tensor:
    """The cameras selected by every part.

    Args:
        appearance: the :class:`~torchtrack.appearance.Appearance` of the predicted state.
        settings: :class:`~torchtrack.config.SelectionSettings`.

    Returns:
        (B, C, P) bool: ``mask[b, c, p]`` when part p takes forces from camera c.
    """
    vi = appearance.part_visibility  # (B, C, P)
    if settings.method == "all":
        return torch.ones_like(vi, dtype=torch.bool)
    visible = vi >= settings.min_visibility
    C = vi.shape[1]
    m = min(settings.max_cameras, C)
    if m < C:
        rank = torch.argsort(torch.argsort(-vi, dim=1), dim=1)  # 0 = most visible
        visible = visible & (rank < m)
    return visible
