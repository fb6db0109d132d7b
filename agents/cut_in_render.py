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
LEGEND_HEIGHT = 22  # px of the strip a video frame gets below it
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


def with_legend(frame: np.ndarray) -> np.ndarray:
    """The RGB frame with a strip below it naming each colour of :func:`legend_entries`.

    :param frame: an ``rgb_array`` render, height x width x 3, uint8
    """
    from PIL import Image, ImageDraw, ImageFont

    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be an RGB image (height, width, 3), got shape {frame.shape}")
    image = Image.new("RGB", (frame.shape[1], frame.shape[0] + LEGEND_HEIGHT), "white")
    image.paste(Image.fromarray(frame), (0, 0))
    draw, font = ImageDraw.Draw(image), ImageFont.load_default()
    x, top = 4, frame.shape[0] + (LEGEND_HEIGHT - SWATCH) // 2
    for name, colour in legend_entries():
        draw.rectangle((x, top, x + SWATCH, top + SWATCH), fill=colour, outline="black")
        draw.text((x + SWATCH + 3, top), name, fill="black", font=font)
        x += SWATCH + 10 + int(draw.textlength(name, font=font))
    return np.asarray(image)
