"""Text labels placed where they overlap nothing already drawn, checked on the real renderer.

Placement needs the figure's final layout (positions in pixels), so the caller draws the figure
once and freezes its layout first (:func:`cosim.report.summary.summary_figure`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["marker_box", "place_labels", "text_box"]

# Candidate offsets of a label from its anchor, points: rings of growing radius, eight
# directions each, the diagonals first (they keep the label off a track through the anchor).
_RADII_PT = (7, 14, 24, 36, 52, 72, 96, 126)
_ANGLES_DEG = (45, 135, -45, -135, 0, 180, 90, -90, 22, 158, -22, -158, 68, 112, -68, -112)
_GAP_PX = 2.0     # clearance kept between two labels
_CAREFUL_RINGS = 4   # a spot off the tracks is looked for this close; farther, a label may
                     # cover a track rather than stray from its anchor
_NEAR_PX = 300.0     # how far a label's box reaches past its offset (its size), px, at most


def text_box(text: Any, renderer: Any) -> Any:
    """Display-space bounding box of a Text (or an Annotation) as drawn: its text and the box
    around it if it has one, without an annotation's connector line."""
    from matplotlib.text import Annotation, Text

    if isinstance(text, Annotation):
        text.update_positions(renderer)     # where its offset puts the text, on this renderer
    box = Text.get_window_extent(text, renderer)
    patch = text.get_bbox_patch()
    if patch is not None:   # the frame reaches its pad (a fraction of the font size) beyond
        pad = patch.get_boxstyle().pad * text.get_fontsize() * renderer.points_to_pixels(1.0)
        box = box.padded(pad + patch.get_linewidth() * renderer.points_to_pixels(1.0))
    return box


def marker_box(ax: Any, xy: tuple[float, float], size_pt: float) -> Any:
    """Display-space box of a marker of ``size_pt`` points at data point ``xy``."""
    from matplotlib.transforms import Bbox

    x, y = ax.transData.transform(xy)
    h = size_pt * ax.figure.dpi / 72.0 / 2.0
    return Bbox.from_extents(x - h, y - h, x + h, y + h)


def _ha_va(angle_deg: float) -> tuple[str, str]:
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    ha = "left" if c > 0.3 else "right" if c < -0.3 else "center"
    va = "bottom" if s > 0.3 else "top" if s < -0.3 else "center"
    return ha, va


def place_labels(ax: Any, items: Sequence[tuple[tuple[float, float], str, dict]],
                 renderer: Any, obstacles: Iterable[Any] = (),
                 avoid_xy: np.ndarray | None = None) -> list[Any]:
    """Annotate ``ax`` with each item, at the nearest candidate offset where its text stays
    inside the axes and overlaps no obstacle and no label placed before it.

    Parameters
    ----------
    ax : matplotlib Axes
    items : sequence of ((x, y), text, style)
        Anchor in data coordinates, the label's text, keyword arguments of ``ax.annotate``
        (colour, font, bbox). A label moved off its first ring gets a thin connector line in
        its colour.
    renderer : matplotlib renderer
        The one the figure is saved with (its final layout).
    obstacles : iterable of Bbox
        Display-space boxes to keep clear (markers, other texts).
    avoid_xy : ndarray (M, 2), optional
        Data points a label should rather not cover (the tracks): a spot covering none on the
        first rings is taken if there is one, else the nearest spot clear of labels and
        obstacles.

    Returns
    -------
    list of Annotation
        One per item that found room; an item with no free spot within the largest ring is
        left out rather than drawn over another.
    """
    taken = list(obstacles)
    frame = ax.get_window_extent(renderer)
    soft = (np.empty((0, 2)) if avoid_xy is None or len(avoid_xy) == 0
            else ax.transData.transform(np.asarray(avoid_xy, dtype=float)))
    placed = []
    for xy, text, style in items:
        ann = None
        near = soft
        if soft.size:   # only points within reach of the careful rings can be covered
            ax_, ay_ = ax.transData.transform(xy)
            reach = _NEAR_PX + _RADII_PT[_CAREFUL_RINGS - 1] * renderer.points_to_pixels(1.0)
            near = soft[(np.abs(soft[:, 0] - ax_) < reach) & (np.abs(soft[:, 1] - ay_) < reach)]
        for careful in ((True, False) if near.size else (False,)):
            ann = _first_free(ax, xy, text, style, renderer, frame, taken,
                              near if careful else None,
                              _RADII_PT[:_CAREFUL_RINGS] if careful else _RADII_PT)
            if ann is not None:
                placed.append(ann)
                taken.append(text_box(ann, renderer).padded(_GAP_PX))
                break
    return placed


def _first_free(ax, xy, text, style, renderer, frame, taken, soft, radii):
    """The first candidate annotation clear of the frame's edges, of ``taken`` boxes and (if
    given) of the display points ``soft``; None if every candidate collides."""
    for radius in radii:
        for angle in _ANGLES_DEG:
            dx = radius * math.cos(math.radians(angle))
            dy = radius * math.sin(math.radians(angle))
            ha, va = _ha_va(angle)
            kw = dict(style)
            if radius > _RADII_PT[0]:
                kw.setdefault("arrowprops", dict(arrowstyle="-", lw=0.6, shrinkA=0, shrinkB=1,
                                                 color=style.get("color", "k")))
            cand = ax.annotate(text, xy, xytext=(dx, dy), textcoords="offset points", ha=ha,
                               va=va, annotation_clip=False, **kw)
            cand.set_in_layout(False)
            box = text_box(cand, renderer)
            inside = (box.x0 >= frame.x0 and box.x1 <= frame.x1 and box.y0 >= frame.y0
                      and box.y1 <= frame.y1)
            if (inside and not any(box.overlaps(b) for b in taken)
                    and (soft is None or not _covers(box, soft))):
                return cand
            cand.remove()
    return None


def _covers(box: Any, pts: np.ndarray) -> bool:
    return bool(np.any((pts[:, 0] >= box.x0) & (pts[:, 0] <= box.x1)
                       & (pts[:, 1] >= box.y0) & (pts[:, 1] <= box.y1)))
