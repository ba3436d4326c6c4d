"""One colour per box source, shared by every renderer.

Colours come from the Okabe-Ito palette (Okabe & Ito 2008), which stays distinguishable under
the common colour-vision deficiencies and reads well on a white background. GT is always the
palette's bluish green; each label source has its own hue. Sources not listed get a neutral grey
so a new stage still renders (and is named in the legend) instead of failing.
"""

from __future__ import annotations

#: Okabe-Ito colours as RGB 0-255.
OKABE_ITO: dict[str, tuple[int, int, int]] = {
    "black": (0, 0, 0),
    "orange": (230, 159, 0),
    "sky_blue": (86, 180, 233),
    "bluish_green": (0, 158, 115),
    "yellow": (240, 228, 66),
    "blue": (0, 114, 178),
    "vermillion": (213, 94, 0),
    "reddish_purple": (204, 121, 167),
}

GT_SOURCE = "gt"

#: Box source -> RGB. Keys are the values of the ``source`` column of ``schemas.LABELS``.
SOURCE_RGB: dict[str, tuple[int, int, int]] = {
    GT_SOURCE: OKABE_ITO["bluish_green"],
    "gbs": OKABE_ITO["orange"],
    "local": OKABE_ITO["sky_blue"],
    "global": OKABE_ITO["blue"],
    "discovery": OKABE_ITO["reddish_purple"],
    "student": OKABE_ITO["vermillion"],
}
UNKNOWN_SOURCE_RGB: tuple[int, int, int] = (120, 120, 120)

#: Display order of sources in legends.
SOURCE_ORDER: tuple[str, ...] = tuple(SOURCE_RGB)

POINT_RGB: tuple[int, int, int] = (90, 90, 90)
EGO_RGB: tuple[int, int, int] = OKABE_ITO["black"]
RING_RGB: tuple[int, int, int] = (200, 200, 200)
BACKGROUND_RGB: tuple[int, int, int] = (255, 255, 255)


def source_family(source: str) -> str:
    """The palette key of a source string: ``"gbs:fnp"`` -> ``"gbs"``, ``"GT"`` -> ``"gt"``."""
    return str(source).split(":", 1)[0].strip().lower()


def source_rgb(source: str) -> tuple[int, int, int]:
    """RGB 0-255 of a source (method suffixes such as ``gbs:default`` share their family's colour)."""
    return SOURCE_RGB.get(source_family(source), UNKNOWN_SOURCE_RGB)


def source_bgr(source: str) -> tuple[int, int, int]:
    """BGR 0-255 of a source, for OpenCV drawing."""
    r, g, b = source_rgb(source)
    return (b, g, r)


def source_hex(source: str) -> str:
    """``#rrggbb`` of a source, for matplotlib."""
    return "#{:02x}{:02x}{:02x}".format(*source_rgb(source))


def legend_order(sources: list[str] | set[str]) -> list[str]:
    """Source families present in ``sources``, known ones in :data:`SOURCE_ORDER` first."""
    fams = {source_family(s) for s in sources}
    known = [s for s in SOURCE_ORDER if s in fams]
    return known + sorted(fams - set(known))


def rgb_to_bgr(rgb: tuple[int, int, int]) -> tuple[int, int, int]:
    return (rgb[2], rgb[1], rgb[0])
