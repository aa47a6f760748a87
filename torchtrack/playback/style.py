"""The playback's colours (one per part, never grey) and its font."""

from __future__ import annotations

import functools

__all__ = ["PART_COLOURS", "part_colour", "force_colour"]

#: Part colours (RGB), in ``model.part_names`` order, repeating after twelve parts. None of
#: them is grey, so a drawn part pixel never equals a (grey) image pixel.
PART_COLOURS: tuple[tuple[int, int, int], ...] = (
    (230, 25, 75),
    (60, 180, 75),
    (255, 200, 20),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 220, 230),
    (240, 50, 230),
    (170, 230, 50),
    (0, 128, 128),
    (170, 110, 40),
    (128, 0, 0),
)

_IMAGE_CONTOUR = (235, 235, 235)  # observed contour points z: light grey
_DIM = 0.8  # the input frame is dimmed so that the part colours stand out
_PANEL_BG = (24, 24, 24)
_TEXT = (235, 235, 235)
_MUTED = (130, 130, 130)


def part_colour(p: int) -> tuple[int, int, int]:
    """RGB colour of part ``p`` (index into ``model.part_names``): its contour dots and swatch."""
    return PART_COLOURS[p % len(PART_COLOURS)]


def force_colour(p: int) -> tuple[int, int, int]:
    """RGB colour of the force lines of part ``p``: its colour halfway to white."""
    return tuple(int(round((c + 255) / 2)) for c in part_colour(p))  # type: ignore[return-value]


@functools.lru_cache(maxsize=16)
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()
