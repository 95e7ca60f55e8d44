"""compose_top / encode_jpeg (patchmon.overlay, shared by the live view and review): pixels checked
by hand on small synthetic images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from patchmon.contracts import InterventionSignal
from patchmon.overlay import (
    ARM_COLORS,
    P_ALPHA,
    OverlayError,
    compose_top,
    encode_jpeg,
    normalize_map,
    upsample,
)

H, W, h, w = 48, 64, 6, 8  # 8×8-pixel patches


def _sig(arm: str = "left", **kw) -> InterventionSignal:
    return InterventionSignal(
        arm=arm, y=kw.pop("y", False), rho=0.0, policy_id="p", q=np.zeros(7), tau=np.zeros(7), **kw
    )


def _img() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(40, 200, (H, W, 3), dtype=np.uint8)


def test_layers_off_or_nothing_to_draw_is_identical() -> None:
    img = _img()
    P = np.zeros((h, w))
    P[1, 2] = 1
    sig = {"left": _sig(P=P, X=P, region=P > 0, box=(0, 0, 10, 10))}
    for layers in (set(), []):
        out = compose_top(img, sig, layers)
        assert out is not img and np.array_equal(out, img)
    # layers on, but the signal carries no maps and no box (NullMonitor, or a recording
    # without maps)
    assert np.array_equal(compose_top(img, {"left": _sig()}, {"P", "X", "K"}), img)
    assert np.array_equal(compose_top(img, {}, {"P", "X", "K"}), img)


def test_p_mask_tints_exactly_its_patches() -> None:
    img = _img()
    P = np.zeros((h, w), bool)
    P[2, 3] = P[4, 0] = True
    out = compose_top(img, {"left": _sig(P=P)}, {"P"})
    changed = np.any(out != img, axis=2)
    expected = np.zeros((H, W), bool)
    expected[16:24, 24:32] = expected[32:40, 0:8] = True
    assert np.array_equal(changed, expected)
    color = np.array(ARM_COLORS["left"], float)
    want = np.round((1 - P_ALPHA) * img[16:24, 24:32] + P_ALPHA * color)
    assert np.abs(out[16:24, 24:32].astype(float) - want).max() <= 1


def test_each_arm_tints_in_its_colour() -> None:
    img = np.full((H, W, 3), 128, np.uint8)
    Pl = np.zeros((h, w))
    Pl[0, 0] = 1
    Pr = np.zeros((h, w))
    Pr[5, 7] = 1
    out = compose_top(
        img,
        {"left": _sig(P=Pl), "right": _sig("right", P=Pr)},
        {"P"},
        colors={"left": (0, 0, 255), "right": (255, 0, 0)},
    )
    assert out[0, 0, 2] > 128 and out[0, 0, 0] < 128  # bluish
    assert out[-1, -1, 0] > 128 and out[-1, -1, 2] < 128  # reddish


def test_k_outline_drawn_at_the_box() -> None:
    img = np.full((H, W, 3), 100, np.uint8)
    out = compose_top(
        img, {"right": _sig("right", box=(10, 12, 30, 40))}, {"K"}, colors={"right": (255, 0, 0)}
    )
    red = np.all(out == (255, 0, 0), axis=2)
    assert red[12, 10:30].all() and red[39, 10:30].all()  # top and bottom edges
    assert red[12:40, 10].all() and red[12:40, 29].all()  # left and right edges
    assert not red[20:32, 14:26].any()  # inside stays the image
    assert not red[:10].any() and not red[:, 32:].any()  # nothing outside the box
    assert np.array_equal(out[0:10], img[0:10])


def test_k_region_highlighted() -> None:
    img = np.full((H, W, 3), 100, np.uint8)
    region = np.zeros((h, w), bool)
    region[1:3, 1:3] = True
    out = compose_top(img, {"left": _sig(region=region)}, {"K"})
    changed = np.any(out != img, axis=2)
    assert changed[8:24, 8:24].all() and changed.sum() == 16 * 16


def test_x_heatmap_where_x_is_positive_only() -> None:
    img = np.full((H, W, 3), 100, np.uint8)
    X = np.zeros((h, w))
    X[3, 3] = 1.0
    X[0, 0] = 0.3
    out = compose_top(img, {"left": _sig(X=X)}, {"X"})
    changed = np.any(out != img, axis=2)
    assert changed[24:32, 24:32].all() and changed[0:8, 0:8].all() and changed.sum() == 128
    # stronger innovation, stronger blend
    d = np.abs(out.astype(int) - 100).sum(axis=2)
    assert d[28, 28] > d[4, 4]


def test_recorded_maps_quantised_to_255_draw_the_same() -> None:
    img = _img()
    P = np.zeros((h, w))
    P[2, 2] = 1.0
    X = np.zeros((h, w))
    X[1, 5] = 0.5
    live = compose_top(img, {"left": _sig(P=P, X=X)}, {"P", "X"})
    q = {"left": _sig(P=np.round(P * 255).astype(float), X=np.round(X * 255).astype(float))}
    assert np.abs(compose_top(img, q, {"P", "X"}).astype(int) - live).max() <= 2
    # region rebuilt as 0/1 floats, maps missing
    r = np.zeros((h, w))
    r[0, 0] = 1.0
    out = compose_top(img, {"left": _sig(region=r)}, {"P", "X", "K"})
    assert np.any(out[0:8, 0:8] != img[0:8, 0:8]) and np.array_equal(out[8:], img[8:])


def test_bad_inputs_are_named() -> None:
    with pytest.raises(OverlayError, match="unknown overlay layer"):
        compose_top(_img(), {}, {"Q"})
    with pytest.raises(OverlayError, match=r"\(H, W, 3\) uint8"):
        compose_top(np.zeros((4, 4), np.uint8), {}, {"P"})
    with pytest.raises(OverlayError, match=r"\(h, w\)"):
        normalize_map(np.zeros(5))


def test_upsample_nearest_and_normalize() -> None:
    g = np.arange(6, dtype=float).reshape(2, 3)
    up = upsample(g, 4, 6)
    assert up.shape == (4, 6) and up[0, 0] == 0 and up[3, 5] == 5 and up[1, 2] == 1
    assert normalize_map(np.array([[0, 255]])).tolist() == [[0.0, 1.0]]
    assert normalize_map(np.array([[np.nan, 0.5]])).tolist() == [[0.0, 0.5]]


def test_encode_jpeg_round_trip() -> None:
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([xx * 4, yy * 5, np.full_like(xx, 90)], axis=2).astype(np.uint8)  # smooth, RGB
    img[10:20, 10:30] = (220, 30, 30)
    data = encode_jpeg(img, 90)
    assert data[:2] == b"\xff\xd8"
    back = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 6
    assert len(encode_jpeg(img, 10)) < len(data)
    with pytest.raises(OverlayError):
        encode_jpeg(img, 0)


def test_the_view_and_review_use_the_same_implementation() -> None:
    import frontend.view
    from backend.data import review

    assert frontend.view.compose_top is compose_top
    assert review.compose_top is compose_top
