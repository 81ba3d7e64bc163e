"""Middlebury flow colouring against hand-computed wheel values."""

import numpy as np
import pytest

from eval.colors import color_wheel, color_wheel_image, flow_to_rgb


def one(u, v, max_flow=1.0):
    return tuple(int(c) for c in flow_to_rgb(np.array([[[u]], [[v]]], float), max_flow=max_flow)[0, 0])


def test_wheel_segments():
    wheel = color_wheel()
    assert wheel.shape == (55, 3)
    np.testing.assert_array_equal(wheel[0], [255, 0, 0])      # RY start: red
    np.testing.assert_array_equal(wheel[15], [255, 255, 0])   # YG start: yellow
    np.testing.assert_array_equal(wheel[21], [0, 255, 0])     # GC start: green
    np.testing.assert_array_equal(wheel[25], [0, 255, 255])   # CB start: cyan
    np.testing.assert_array_equal(wheel[36], [0, 0, 255])     # BM start: blue
    np.testing.assert_array_equal(wheel[49], [255, 0, 255])   # MR start: magenta
    np.testing.assert_array_equal(wheel[13], [255, np.floor(255 * 13 / 15), 0])


def test_directions_by_hand():
    # right: atan2(-0.0, -1) = -pi (the signed zero, as in the Middlebury code) -> fk = 0 = RY[0] = red
    assert one(1.0, 0.0) == (255, 0, 0)
    # just above the seam: fk -> 54 = MR[5] = (255, 0, 255 - floor(255 * 5 / 6)) = (255, 0, 43)
    assert one(1.0, -1e-12) == (255, 0, 43)
    # down (v > 0): fk = 13.5, halfway between RY[13] (255, 221, 0) and RY[14] (255, 238, 0)
    assert one(0.0, 1.0) == (255, 229, 0)
    # left: fk = 27 = CB[2] = (0, 255 - floor(255 * 2 / 11), 255) = (0, 209, 255)
    assert one(-1.0, 0.0) == (0, 209, 255)
    # up: fk = 40.5 between BM[4] (78, 0, 255) and BM[5] (98, 0, 255)
    assert one(0.0, -1.0) == (88, 0, 255)
    # half length: 1 - 0.5 (1 - c): right -> (255, 127.5, 127.5); left -> (127.5, 232, 255)
    assert one(0.5, 0.0) == (255, 127, 127)
    assert one(-0.5, 0.0) == (127, 232, 255)
    # beyond max_flow: 0.75 c
    assert one(2.0, 0.0) == (191, 0, 0)
    assert one(-2.0, 0.0) == (0, 156, 191)
    assert one(0.0, 0.0) == (255, 255, 255)


def test_mask_default_max_and_errors():
    flow = np.zeros((2, 2, 3))
    flow[0, 0, 0] = 4.0
    flow[0, 1, 1] = 2.0
    flow[1, 1, 2] = np.nan
    mask = np.ones((2, 3), bool)
    mask[0, 1] = False
    img = flow_to_rgb(flow, mask=mask, background=(10, 20, 30))
    assert img.dtype == np.uint8 and img.shape == (2, 3, 3)
    assert tuple(img[0, 0]) == (255, 0, 0)             # the largest shown flow is full saturation
    assert tuple(img[1, 1]) == (255, 127, 127)         # half of it
    assert tuple(img[0, 1]) == (10, 20, 30) and tuple(img[1, 2]) == (10, 20, 30)
    with pytest.raises(ValueError, match=r"\(2, H, W\)"):
        flow_to_rgb(np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="mask"):
        flow_to_rgb(flow, mask=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="max_flow"):
        flow_to_rgb(flow, max_flow=-1.0)


def test_wheel_image():
    img = color_wheel_image(33)
    assert img.shape == (33, 33, 3)
    assert tuple(img[16, 16]) == (255, 255, 255) and tuple(img[0, 0]) == (0, 0, 0)
    # (16, 0) with max_flow 16.5: 1 - (16 / 16.5) (1 - 0) = 0.0303 -> 7
    assert tuple(img[16, 32]) == (255, 7, 7)
