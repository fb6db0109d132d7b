"""How a cut-in render is coloured and explained: the ego in a colour no label has, and a legend.

highway-env draws its ego green, the colour of the ``less`` aggressiveness level; every render of
a cut-in (the stress test's ``--video``, scripts/render_cut_in.py, docs/cut_in.png) paints the ego
:data:`EGO_COLOUR` instead and names each colour in a legend.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.graphics import VehicleGraphics

from transfusor_env.envs.vehicles import TRANSFUSOR_IDLE_COLOR
from transfusor_env.labels import AGGRESSIVENESS, AGGRESSIVENESS_COLOURS

EGO_COLOUR = (255, 160, 0)  # orange: unlike the levels' green, blue and red, lilac and highway-env's blue
LEGEND_ROW_HEIGHT = 22  # px of each row of the legend a video frame gets below it
SWATCH = 12  # px


def legend_entries() -> list[tuple[str, tuple[int, int, int]]]:
    """(what, RGB 0-255) of every colour in a cut-in render, the ego first."""
    return [
        ("ego", EGO_COLOUR),
        *((f"lane change: {level}", AGGRESSIVENESS_COLOURS[level]) for level in AGGRESSIVENESS),
        ("Transfusor, lane keeping", TRANSFUSOR_IDLE_COLOR),
        ("IDM traffic, highway-env cutter", VehicleGraphics.BLUE),
    ]


def paint_ego(env) -> None:
    """Draw ``env``'s ego in EGO_COLOUR from now on (call after each reset: it makes a new ego).

    :param env: a highway-env environment, wrapped or not
    """
    env.unwrapped.vehicle.color = EGO_COLOUR


def _legend_layout(draw, font, width: int) -> list[tuple[int, int, str, tuple[int, int, int]]]:
    """(x, row, name, colour) of each entry, wrapped onto a new row where the frame's width ends."""
    layout, x, row = [], 4, 0
    for name, colour in legend_entries():
        entry_width = SWATCH + 10 + int(draw.textlength(name, font=font))
        if x > 4 and x + entry_width > width:
            x, row = 4, row + 1
        layout.append((x, row, name, colour))
        x += entry_width
    return layout


def with_legend(frame: np.ndarray) -> np.ndarray:
    """The RGB frame with rows below it naming each colour of :func:`legend_entries`.

    :param frame: an ``rgb_array`` render, height x width x 3, uint8
    """
    from PIL import Image, ImageDraw, ImageFont

    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be an RGB image (height, width, 3), got shape {frame.shape}")
    height, width = frame.shape[:2]
    font = ImageFont.load_default()
    layout = _legend_layout(ImageDraw.Draw(Image.new("RGB", (1, 1))), font, width)
    image = Image.new("RGB", (width, height + LEGEND_ROW_HEIGHT * (layout[-1][1] + 1)), "white")
    image.paste(Image.fromarray(frame), (0, 0))
    draw = ImageDraw.Draw(image)
    for x, row, name, colour in layout:
        top = height + row * LEGEND_ROW_HEIGHT + (LEGEND_ROW_HEIGHT - SWATCH) // 2
        draw.rectangle((x, top, x + SWATCH, top + SWATCH), fill=colour, outline="black")
        draw.text((x + SWATCH + 3, top), name, fill="black", font=font)
    return np.asarray(image)
