"""Flow visualisation with the Middlebury colour wheel (Baker et al., "A Database and Evaluation
Methodology for Optical Flow", 2011).

The wheel has 55 hues in six segments (red-yellow 15, yellow-green 6, green-cyan 4, cyan-blue 11,
blue-magenta 13, magenta-red 6). A flow vector (u, v) (image coordinates: v points down) gets the
hue at ``fk = (atan2(-v, -u) / pi + 1) / 2 * 54``, interpolated linearly between neighbouring hues,
and a saturation given by its length relative to ``max_flow``: ``colour = 1 - r (1 - hue)`` for
``r = |flow| / max_flow <= 1``; longer vectors get ``0.75 * hue``. At full saturation rightwards is
red, downwards (v > 0) orange-yellow, leftwards cyan, upwards blue; zero flow is white.
"""

from __future__ import annotations

import numpy as np

from eval._checks import real_array

__all__ = ["color_wheel", "color_wheel_image", "flow_to_rgb"]

_SEGMENTS = (("RY", 15), ("YG", 6), ("GC", 4), ("CB", 11), ("BM", 13), ("MR", 6))


def color_wheel() -> np.ndarray:
    """(55, 3) float64 hues in 0..255 (the Middlebury ``makeColorwheel``)."""
    rows = []
    for name, n in _SEGMENTS:
        ramp = np.floor(255.0 * np.arange(n) / n)
        seg = np.zeros((n, 3))
        if name == "RY":
            seg[:, 0], seg[:, 1] = 255, ramp
        elif name == "YG":
            seg[:, 0], seg[:, 1] = 255 - ramp, 255
        elif name == "GC":
            seg[:, 1], seg[:, 2] = 255, ramp
        elif name == "CB":
            seg[:, 1], seg[:, 2] = 255 - ramp, 255
        elif name == "BM":
            seg[:, 2], seg[:, 0] = 255, ramp
        else:  # MR
            seg[:, 2], seg[:, 0] = 255 - ramp, 255
        rows.append(seg)
    return np.concatenate(rows)


def flow_to_rgb(flow, mask=None, max_flow: float | None = None, background=(0, 0, 0)) -> np.ndarray:
    """Colour-code a flow field.

    Args:
        flow: (2, H, W) flow (dx, dy) in any unit.
        mask: optional (H, W) bool; pixels outside it (and pixels with non-finite flow) get ``background``.
        max_flow: flow length shown at full saturation; default the largest finite length among the
            shown pixels (1 if all are zero).
        background: RGB of hidden pixels.
    Returns:
        (H, W, 3) uint8 RGB image.
    """
    flow = real_array("flow", flow)  # (complex: coloured without the imaginary part; bool: 0 / 1)
    if flow.ndim != 3 or flow.shape[0] != 2:
        raise ValueError(f"flow must have shape (2, H, W), got {flow.shape}")
    h, w = flow.shape[1:]
    show = np.isfinite(flow[0]) & np.isfinite(flow[1])
    if mask is not None:
        mask = real_array("mask", mask, allow_bool=True, dtype=bool)  # (a string mask: every pixel shown)
        if mask.shape != (h, w):
            raise ValueError(f"mask {mask.shape} does not match the flow's {(h, w)}")
        show &= mask
    u = np.where(show, flow[0], 0.0)
    v = np.where(show, flow[1], 0.0)
    rad = np.hypot(u, v)
    if max_flow is None:
        max_flow = float(rad.max()) if show.any() else 0.0
        if max_flow <= 0:
            max_flow = 1.0
    if not max_flow > 0:
        raise ValueError(f"max_flow must be positive, got {max_flow}")
    rad = rad / max_flow
    wheel = color_wheel() / 255.0
    ncols = wheel.shape[0]
    angle = np.arctan2(-v, -u) / np.pi
    fk = (angle + 1.0) / 2.0 * (ncols - 1)
    k0 = np.floor(fk).astype(np.int64)
    k1 = k0 + 1
    k1[k1 == ncols] = 0
    f = (fk - k0)[..., None]
    col = (1 - f) * wheel[k0] + f * wheel[k1]
    inside = (rad <= 1)[..., None]
    col = np.where(inside, 1 - rad[..., None] * (1 - col), col * 0.75)
    # floor as the Middlebury code does; the tiny offset keeps exact wheel values (e.g. 43/255 * 255)
    # from rounding down by one.
    img = np.floor(255.0 * col + 1e-7).astype(np.uint8)
    img[~show] = np.asarray(background, dtype=np.uint8)
    return img


def color_wheel_image(size: int = 64) -> np.ndarray:
    """(size, size, 3) uint8 legend: the flow (x - c, y - c) coloured with max_flow = size / 2,
    outside the unit disc black."""
    c = (size - 1) / 2.0
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    flow = np.stack([xs - c, ys - c])
    inside = np.hypot(flow[0], flow[1]) <= size / 2.0
    return flow_to_rgb(flow, mask=inside, max_flow=size / 2.0)
