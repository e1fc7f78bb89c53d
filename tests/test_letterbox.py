"""Letterbox transform: exact, invertible coordinate mapping that agrees with the pixels it moves."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edge_runtime.preprocess.letterbox import LetterboxTransform, letterbox_transform
from edge_runtime.waterscenes.schema import SEMANTIC_IGNORE

# (src, dst) as (width, height): downscale, upscale, square, non-square, portrait, odd rounding
SIZE_PAIRS = [
    ((1920, 1080), (320, 320)),
    ((1920, 1080), (640, 384)),
    ((200, 100), (640, 384)),
    ((100, 300), (320, 320)),
    ((1001, 700), (320, 320)),
    ((333, 777), (384, 640)),
    ((64, 48), (320, 320)),
]


@pytest.mark.parametrize(("src", "dst"), SIZE_PAIRS)
def test_points_and_boxes_round_trip(src: tuple[int, int], dst: tuple[int, int]) -> None:
    t = letterbox_transform(src, dst)
    rng = np.random.default_rng(1)
    uv = rng.uniform(-50, 1.2 * max(src), size=(200, 2))
    np.testing.assert_allclose(t.points_from(t.points_to(uv)), uv, atol=1e-6)
    np.testing.assert_allclose(t.points_to(t.points_from(uv)), uv, atol=1e-6)
    corners = np.sort(rng.uniform(0, max(src), size=(50, 2, 2)), axis=1)  # x1 < x2, y1 < y2
    boxes = corners.transpose(0, 2, 1).reshape(-1, 4)[:, [0, 2, 1, 3]]
    np.testing.assert_allclose(t.boxes_from(t.boxes_to(boxes)), boxes, atol=1e-6)


@pytest.mark.parametrize(("src", "dst"), SIZE_PAIRS)
def test_image_fills_one_side_centred(src: tuple[int, int], dst: tuple[int, int]) -> None:
    t = letterbox_transform(src, dst)
    (rw, rh), (dw, dh) = t.resized_size, dst
    assert rw == dw or rh == dh
    assert rw <= dw and rh <= dh
    assert abs((dw - rw) - 2 * t.pad_x) <= 1 and abs((dh - rh) - 2 * t.pad_y) <= 1
    # the source image's outer edges land on the content's edges
    src_corners = np.array([[0.0, 0.0], [src[0], src[1]]])
    np.testing.assert_allclose(t.points_to(src_corners), [[t.pad_x, t.pad_y], [t.pad_x + rw, t.pad_y + rh]])


def test_known_mapping_1920x1080_to_320() -> None:
    t = letterbox_transform((1920, 1080), (320, 320))
    assert (t.resized_size, t.pad_x, t.pad_y) == ((320, 180), 0, 70)
    np.testing.assert_allclose(t.points_to([[960.0, 540.0], [6.0, 3.0]]), [[160.0, 160.0], [1.0, 70.5]])


def _rectangle_image(src: tuple[int, int], box: tuple[int, int, int, int], channels: int | None) -> np.ndarray:
    shape = (src[1], src[0]) if channels is None else (src[1], src[0], channels)
    img = np.zeros(shape, np.uint8)
    x1, y1, x2, y2 = box
    img[y1:y2, x1:x2] = 255  # covers pixels x1..x2-1: the box's edges are x1 and x2
    return img


@pytest.mark.parametrize(("src", "dst"), SIZE_PAIRS)
@pytest.mark.parametrize("channels", [None, 3])
def test_box_maps_where_the_pixels_went(src: tuple[int, int], dst: tuple[int, int], channels: int | None) -> None:
    box = (src[0] // 5, src[1] // 3, src[0] // 5 + src[0] // 3, src[1] // 3 + src[1] // 2)
    t = letterbox_transform(src, dst)
    out = t.image(_rectangle_image(src, box, channels), pad_value=0)
    assert out.shape[:2] == (dst[1], dst[0])
    gray = out.astype(np.float64) if channels is None else out[..., 0].astype(np.float64)
    x1, y1, x2, y2 = t.boxes_to(np.array(box, np.float64))[0]
    # the mass of the drawn rectangle is centred on the mapped box's centre
    ys, xs = np.mgrid[0 : dst[1], 0 : dst[0]] + 0.5
    centre = np.array([(xs * gray).sum(), (ys * gray).sum()]) / gray.sum()
    np.testing.assert_allclose(centre, [(x1 + x2) / 2, (y1 + y2) / 2], atol=0.5)
    # lit pixels lie within the box (up to the interpolation kernel), and the box's core is full
    margin = max(1.0, t.scale)
    lit_y, lit_x = np.nonzero(gray > 0)
    assert lit_x.min() >= np.floor(x1 - margin) and lit_x.max() + 1 <= np.ceil(x2 + margin)
    assert lit_y.min() >= np.floor(y1 - margin) and lit_y.max() + 1 <= np.ceil(y2 + margin)
    core = gray[int(np.ceil(y1 + margin)) : int(y2 - margin), int(np.ceil(x1 + margin)) : int(x2 - margin)]
    assert core.size > 0 and (core == 255).all()


@pytest.mark.parametrize(("src", "dst"), SIZE_PAIRS)
def test_mask_pixels_follow_the_box_mapping_and_pad_is_ignore(src: tuple[int, int], dst: tuple[int, int]) -> None:
    box = (src[0] // 4, src[1] // 5, src[0] // 4 + src[0] // 2 + 1, src[1] // 5 + src[1] // 3 + 1)
    mask = np.full((src[1], src[0]), 8, np.uint8)  # water
    x1, y1, x2, y2 = box
    mask[y1:y2, x1:x2] = 3
    t = letterbox_transform(src, dst)
    out = t.mask(mask)
    assert out.dtype == np.uint8 and out.shape == (dst[1], dst[0])
    (rw, rh), px, py = t.resized_size, t.pad_x, t.pad_y
    content = np.zeros(out.shape, bool)
    content[py : py + rh, px : px + rw] = True
    assert (out[~content] == SEMANTIC_IGNORE).all()
    # nearest neighbour: a pixel is the object exactly when its centre lies inside the mapped box
    bx1, by1, bx2, by2 = t.boxes_to(np.array(box, np.float64))[0]
    ys, xs = np.mgrid[0 : dst[1], 0 : dst[0]] + 0.5
    inside = (xs >= bx1) & (xs < bx2) & (ys >= by1) & (ys < by2)
    np.testing.assert_array_equal(out[content] == 3, inside[content])
    assert (out[content & ~inside] == 8).all()


def test_mask_keeps_any_dtype_and_channels() -> None:
    t = letterbox_transform((40, 20), (16, 16))
    ids = np.arange(40 * 20, dtype=np.int64).reshape(20, 40)
    out = t.mask(ids, pad_value=-1)
    assert out.dtype == np.int64 and set(np.unique(out[t.pad_y : t.pad_y + 8, :])) <= set(ids.ravel())
    assert (out[: t.pad_y] == -1).all()
    stacked = t.mask(np.stack([ids, ids], axis=-1), pad_value=-1)
    np.testing.assert_array_equal(stacked[..., 1], out)
    flags = t.mask(np.ones((20, 40), bool), pad_value=False)
    assert flags.dtype == bool and flags.sum() == 16 * 8


def test_image_padding_value_and_grayscale() -> None:
    t = letterbox_transform((1920, 1080), (320, 320))
    out = t.image(np.full((1080, 1920, 3), 7, np.uint8))
    assert (out[:70] == 114).all() and (out[250:] == 114).all() and (out[70:250] == 7).all()
    assert t.image(np.zeros((1080, 1920), np.uint8)).shape == (320, 320)


def test_wrong_input_shapes_are_named() -> None:
    t = letterbox_transform((1920, 1080), (320, 320))
    with pytest.raises(ValueError, match=r"1920x1080"):
        t.image(np.zeros((1920, 1080, 3), np.uint8))
    with pytest.raises(ValueError, match=r"uv must have shape \(N, 2\)"):
        t.points_to(np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"xyxy"):
        t.boxes_to(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="does not fit"):
        t.mask(np.zeros((1080, 1920), bool))  # 255 is no bool
    with pytest.raises(ValueError, match="width, height"):
        letterbox_transform((1920, 0), (320, 320))
    with pytest.raises(ValueError, match="outside"):
        LetterboxTransform((1920, 1080), (320, 320), 1 / 6, pad_x=0, pad_y=200)


def test_dict_round_trip_through_json() -> None:
    t = letterbox_transform((1001, 700), (384, 640))
    again = LetterboxTransform.from_dict(json.loads(json.dumps(t.to_dict())))
    assert again == t
    bad = t.to_dict()
    del bad["pad_y"]
    with pytest.raises(ValueError, match="pad_y"):
        LetterboxTransform.from_dict(bad)
    with pytest.raises(ValueError, match="non-numeric"):
        LetterboxTransform.from_dict({**t.to_dict(), "scale": "wide"})
