"""``llgd_client.draw``: jaw edges in the jaw colour, opening edges in the opening colour,
on the right pixels, and the prompt as a caption."""

from __future__ import annotations

import numpy as np
import pytest

from llgd_client import Grasp, draw
from llgd_client._drawing import JAW_RGB, OPENING_RGB


def grasp(x: float, y: float, w: float, h: float, corners) -> Grasp:
    return Grasp(x, y, w, h, 0.0, tuple(corners), 1.0)


# An axis-aligned grasp: opening along x (width 40), jaws along y (height 20).
G = grasp(60, 50, 40, 20, [(40, 40), (80, 40), (80, 60), (40, 60)])
GRAY = np.full((100, 120, 3), 128, np.uint8)


def colour_near(picture: np.ndarray, x: int, y: int, rgb: tuple[int, int, int], radius: int = 1) -> bool:
    patch = picture[y - radius:y + radius + 1, x - radius:x + radius + 1].reshape(-1, 3).astype(int)
    return bool((np.abs(patch - np.array(rgb)).max(axis=1) <= 10).any())


def test_jaws_and_opening_are_drawn_in_their_colours():
    picture = draw(GRAY, [G], scale=1)
    assert picture.shape == GRAY.shape and picture.dtype == np.uint8
    assert colour_near(picture, 80, 50, JAW_RGB) and colour_near(picture, 40, 50, JAW_RGB)  # edges 1-2, 3-0
    assert colour_near(picture, 60, 40, OPENING_RGB) and colour_near(picture, 60, 60, OPENING_RGB)  # 0-1, 2-3
    assert not colour_near(picture, 80, 50, OPENING_RGB) and not colour_near(picture, 60, 40, JAW_RGB)
    assert (picture[5:20, 100:115] == 128).all()  # away from the grasp: untouched
    assert (GRAY == 128).all()  # the input is not drawn on


def test_small_pictures_are_enlarged_and_the_caption_goes_under():
    picture = draw(GRAY, G, prompt="grasp the mug")
    k = 5  # the smallest integer that takes the shorter side (100) to 480 or more
    assert picture.shape[1] == 120 * k and picture.shape[0] > 100 * k
    assert colour_near(picture, int(80.5 * k - 0.5), int(50.5 * k - 0.5), JAW_RGB)
    band = picture[100 * k:]
    assert (band > 200).all(axis=2).any()  # white caption text on the dark band


def test_bgr_order_is_not_assumed():
    red = np.zeros((40, 40, 3), np.uint8)
    red[..., 0] = 255  # RGB red stays red in the RGB picture drawn from it
    assert (draw(red, [], scale=1)[..., 0] == 255).all()


def test_a_bad_scale_is_refused():
    with pytest.raises(ValueError):
        draw(GRAY, [G], scale=0)
