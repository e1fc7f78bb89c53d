"""Training dataset, augmentation and loader on a tiny WaterScenes root written with the real
writer: fields and dtypes, agreement with the runtime's preprocessing, alignment of image, radar,
boxes and masks under augmentation, determinism (seed, epoch, workers), error messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import write_root

from edge_runtime.preprocess.letterbox import letterbox_transform
from edge_runtime.preprocess.revp import RevpConfig, revp_map
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.reader import WaterScenes
from edge_runtime.waterscenes.schema import (
    DETECTION_CLASSES,
    SEMANTIC_CLASSES,
    SEMANTIC_IGNORE,
    Boxes,
    Calibration,
    RadarPoints,
    Sample,
)
from training.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    AugmentConfig,
    WaterScenesDataset,
    build_loader,
    collate,
    normalize_images,
)
from training.data.augment import clip_boxes

WIDTH, HEIGHT = 160, 90
INPUT = (128, 96)  # letterbox 160x90 -> 128x72 content, 12 px padding above and below
HORIZON = 25
WATER = SEMANTIC_CLASSES.index("water")
FOCAL, CX, CY = 150.0, 80.0, 45.0
# detection class, box, BGR colour, radar range (identifies the object's returns in the map)
OBJECTS = (
    ("boat", (20, 30, 50, 55), (0, 0, 255), 10.0),
    ("buoy", (70, 35, 86, 51), (0, 255, 0), 20.0),
    ("ship", (100, 20, 145, 60), (255, 0, 0), 30.0),
)
WATER_RANGE = 100.0
GEOMETRY_ONLY = AugmentConfig(
    flip_p=0.5, scale_range=(0.6, 1.1), translate=0.08, weather_p=0, light_p=0, blur_p=0, noise_p=0
)


def calibration() -> Calibration:
    return Calibration(np.eye(4), np.array([[FOCAL, 0, CX, 0], [0, FOCAL, CY, 0], [0, 0, 1, 0]]))


def radar(uv: np.ndarray, ranges: np.ndarray, project: np.ndarray | None = None) -> RadarPoints:
    """Points at pixels ``uv``; rows where ``project`` is True carry x, y, z but no u, v, so their
    pixel comes from the calibration."""
    n = len(uv)
    depth = np.full(n, 20.0)
    xyz = np.stack([(uv[:, 0] - CX) / FOCAL * depth, (uv[:, 1] - CY) / FOCAL * depth, depth], axis=1)
    u, v = uv[:, 0].astype(float), uv[:, 1].astype(float)
    if project is not None:
        u, v = np.where(project, np.nan, u), np.where(project, np.nan, v)
    return RadarPoints.from_columns(
        timestamp=np.full(n, 1664246698.0), range=ranges, doppler=np.full(n, 1.5), azimuth=np.zeros(n),
        elevation=np.zeros(n), power=np.full(n, 30.0), x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], u=u, v=v,
    )


def object_points(step: int, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """A grid of returns inside every object (3 px from its edges) and on open water; ``offset``
    keeps them off the input's pixel edges (x 0.8), where a mirror is ambiguous by one pixel."""
    uv, ranges = [], []
    for _, (x1, y1, x2, y2), _, rng in OBJECTS:
        for u in np.arange(x1 + 3, x2 - 3, step):
            for v in np.arange(y1 + 3, y2 - 3, step):
                uv.append((u + offset, v + offset))
                ranges.append(rng)
    for u in np.arange(5, 155, 3 * step):
        uv.append((u + offset, 75 + offset))
        ranges.append(WATER_RANGE)
    return np.array(uv, float), np.array(ranges)


def frame(frame_id: str, *, labelled: bool = True, free_space_only: bool = False, empty_radar: bool = False) -> Sample:
    image = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    image[:HORIZON] = (230, 200, 170)
    image[HORIZON:] = (120, 90, 40)
    semantic = np.zeros((HEIGHT, WIDTH), np.uint8)
    semantic[HORIZON:] = WATER
    for name, (x1, y1, x2, y2), colour, _ in OBJECTS:
        image[y1:y2, x1:x2] = colour
        semantic[y1:y2, x1:x2] = SEMANTIC_CLASSES.index(name)
    uv, ranges = object_points(step=4, offset=0.3)
    project = np.arange(len(uv)) % 5 == 0  # some points found through P @ T, as live radar is
    single = RadarPoints.empty() if empty_radar else radar(uv, ranges, project)
    more_uv, more_ranges = object_points(step=4, offset=2.3)  # older frames: other pixels
    accumulated = {
        3: RadarPoints.concat([single, radar(more_uv[::2], more_ranges[::2])]),
        5: RadarPoints.concat([single, radar(more_uv, more_ranges)]),
    }
    free_space = None
    if free_space_only:
        free_space = (semantic == WATER).astype(np.uint8)
    return Sample(
        frame_id=frame_id,
        image=image,
        radar=single,
        calib=calibration(),
        boxes=Boxes(
            np.array([box for _, box, _, _ in OBJECTS], float),
            np.array([DETECTION_CLASSES.index(name) for name, *_ in OBJECTS]),
        ),
        semantic=semantic if labelled and not free_space_only else None,
        free_space=free_space,
        radar_accumulated=accumulated,
        conditions={"time": "night" if frame_id.endswith("2") else "daytime", "weather": "rainy"},
    )


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    frames = [(frame(f"{i:05d}"), "train") for i in range(1, 5)] + [
        (frame("00005", labelled=False, empty_radar=True), "train"),
        (frame("00006", free_space_only=True), "train"),
        (frame("00007"), "val"),
    ]
    return write_root(tmp_path_factory.mktemp("waterscenes"), frames)


def returns(radar_map: torch.Tensor) -> np.ndarray:
    """(N, 2) x, y of the pixels holding a return."""
    ys, xs = np.nonzero(radar_map.numpy().any(axis=0))
    return np.stack([xs, ys], axis=1)


def test_item_fields_match_the_runtime_preprocessing(root: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT)
    item = dataset[0]
    width, height = INPUT
    assert item["image"].dtype == torch.uint8 and item["image"].shape == (3, height, width)
    assert item["radar"].dtype == torch.float32 and item["radar"].shape == (4, height, width)
    assert item["segmentation"].dtype == torch.int64 and item["segmentation"].shape == (height, width)
    assert item["boxes"].dtype == torch.float32 and item["boxes"].shape == (3, 4)
    assert item["classes"].dtype == torch.int64
    assert item["frame_id"] == "00001" and item["conditions"] == {"time": "daytime", "weather": "rainy"}

    # exactly what the runtime computes: the shared letterbox and REVP on the loaded frame
    sample = WaterScenes(root).load("00001")
    transform = letterbox_transform(sample.image_size, INPUT)
    np.testing.assert_array_equal(item["image"].numpy(), transform.image(sample.image)[..., ::-1].transpose(2, 0, 1))
    np.testing.assert_array_equal(item["radar"].numpy(), revp_map(sample.radar, transform, RevpConfig(), sample.calib))
    np.testing.assert_allclose(item["boxes"].numpy(), transform.boxes_to(sample.boxes.xyxy), atol=1e-4)
    assert item["classes"].tolist() == [DETECTION_CLASSES.index(name) for name, *_ in OBJECTS]
    # RGB: the boat is pure red in BGR
    cx, cy = (int(v) for v in transform.points_to(np.array([35.0, 42.0]))[0])
    assert item["image"][:, cy, cx].tolist()[0] > 200 > 60 > max(item["image"][1:, cy, cx].tolist())
    # padding rows: grey image, no radar, ignored segmentation
    assert transform.pad_y == 12
    assert (item["image"][:, :12] == 114).all() and (item["radar"][:, :12] == 0).all()
    assert (item["segmentation"][:12] == SEMANTIC_IGNORE).all()
    assert (item["segmentation"][12:-12] != SEMANTIC_IGNORE).all()


def test_empty_radar_pixels_are_exactly_zero(root: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT, augment=GEOMETRY_ONLY, seed=3)
    assert (dataset[4]["radar"] == 0).all()  # frame 00005 has no radar points
    floor = RevpConfig().floor
    for index in (0, 1, 2):
        radar_map = dataset[index]["radar"]
        has_return = (radar_map != 0).any(dim=0)
        assert has_return.sum() > 20
        # every channel of a return pixel is >= floor; every channel elsewhere is exactly 0
        assert (radar_map[:, has_return] >= floor - 1e-6).all()
        assert (radar_map[:, ~has_return] == 0).all()


def test_unlabelled_and_free_space_only_targets(root: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT)
    assert (dataset[4]["segmentation"] == SEMANTIC_IGNORE).all()
    free_space = dataset[5]["segmentation"]
    assert set(free_space.unique().tolist()) == {WATER, SEMANTIC_IGNORE}
    labelled = dataset[0]["segmentation"]
    # water only where the labelled frame has water, ignore everywhere else
    assert torch.equal(free_space == WATER, labelled == WATER)


def test_augmentation_keeps_image_radar_boxes_and_mask_aligned(root: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT, augment=GEOMETRY_ONLY, seed=11)
    plain = WaterScenesDataset(root, "train", input_size=INPUT)[0]
    normalised = {rng: RevpConfig().normalise(np.array([[rng, 0, 0, 0]]))[0, 0] for *_, rng in OBJECTS}
    water_value = RevpConfig().normalise(np.array([[WATER_RANGE, 0, 0, 0]]))[0, 0]
    mirrored = 0
    seen_widths = set()
    for epoch in range(6):
        item = dataset[(epoch, 0)]
        boxes = item["boxes"].numpy()
        assert item["classes"].tolist() == plain["classes"].tolist()  # nothing dropped at this strength
        boat, ship = boxes[0], boxes[2]
        mirrored += int(boat[0] > ship[0])
        seen_widths.add(round(float(boxes[2, 2] - boxes[2, 0]), 1))
        pixels = returns(item["radar"])
        range_channel = item["radar"][0].numpy()
        for (name, *_, rng), box in zip(OBJECTS, boxes):
            x1, y1, x2, y2 = box
            own = pixels[np.isclose(range_channel[pixels[:, 1], pixels[:, 0]], normalised[rng])]
            assert len(own) > 0, name
            centres = own + 0.5
            inside = (centres[:, 0] >= x1) & (centres[:, 0] <= x2) & (centres[:, 1] >= y1) & (centres[:, 1] <= y2)
            assert inside.all(), f"{name}: radar pixels {own[~inside].tolist()} outside its box {box.tolist()}"
            ys, xs = np.nonzero(item["segmentation"].numpy() == SEMANTIC_CLASSES.index(name))
            assert len(xs) > 0
            assert ((xs + 0.5 >= x1 - 0.5) & (xs + 0.5 <= x2 + 0.5)).all(), name
            assert ((ys + 0.5 >= y1 - 0.5) & (ys + 0.5 <= y2 + 0.5)).all(), name
        # the image's object colours sit where the boxes are (one pixel of resampling blur allowed)
        red = item["image"].numpy().astype(int)
        boat_pixels = np.argwhere((red[0] > 200) & (red[1] < 60) & (red[2] < 60))
        x1, y1, x2, y2 = boxes[0]
        assert len(boat_pixels) > 100
        assert (boat_pixels[:, 1] >= x1 - 1).all() and (boat_pixels[:, 1] <= x2).all()
        assert (boat_pixels[:, 0] >= y1 - 1).all() and (boat_pixels[:, 0] <= y2).all()
        # returns on open water land on water in the mask
        water_pixels = pixels[np.isclose(range_channel[pixels[:, 1], pixels[:, 0]], water_value)]
        assert len(water_pixels) > 3
        assert (item["segmentation"].numpy()[water_pixels[:, 1], water_pixels[:, 0]] == WATER).all()
    assert 0 < mirrored < 6, "flip never or always happened: the test proves nothing"
    assert len(seen_widths) > 3, "scale jitter did not vary the boxes"


def test_mirror_moves_every_return_with_the_image(root: Path) -> None:
    flip = AugmentConfig(flip_p=1, scale_range=(1, 1), translate=0, weather_p=0, light_p=0, blur_p=0, noise_p=0)
    plain = WaterScenesDataset(root, "train", input_size=INPUT)[0]
    mirrored = WaterScenesDataset(root, "train", input_size=INPUT, augment=flip)[0]
    # returns with CSV u, v and those found through the calibration alike: none lost, none moved
    assert torch.equal(mirrored["radar"], plain["radar"].flip(-1))
    expected = plain["boxes"][:, [2, 1, 0, 3]] * torch.tensor([-1, 1, -1, 1]) + torch.tensor([128, 0, 128, 0])
    torch.testing.assert_close(mirrored["boxes"], expected)
    assert (mirrored["segmentation"] != plain["segmentation"]).any()


def test_geometry_renders_radar_without_interpolation(root: Path) -> None:
    config = RevpConfig()
    allowed = set(config.normalise(np.array([[r, 0, 0, 0] for r in (10.0, 20.0, 30.0, WATER_RANGE)]))[0].tolist())
    dataset = WaterScenesDataset(root, "train", input_size=INPUT, augment=GEOMETRY_ONLY, radar_frames=5, seed=5)
    for epoch in range(4):
        radar_map = dataset[(epoch, 1)]["radar"]
        values = set(radar_map[0][radar_map[0] != 0].tolist())
        assert values <= allowed  # only the points' own values: nothing blended between pixels
        assert len(values) == len(allowed)


def test_photometric_changes_the_image_only(root: Path) -> None:
    still = AugmentConfig(flip_p=0, scale_range=(1, 1), translate=0, weather_p=1, light_p=1, blur_p=1, noise_p=1)
    plain = WaterScenesDataset(root, "train", input_size=INPUT)[0]
    weathered = WaterScenesDataset(root, "train", input_size=INPUT, augment=still, seed=2)[0]
    for key in ("radar", "segmentation", "boxes", "classes"):
        assert torch.equal(weathered[key], plain[key]), key
    content = slice(12, 84)  # image rows; the padding stays the letterbox grey
    assert (weathered["image"][:, content].float() - plain["image"][:, content].float()).abs().mean() > 3
    assert torch.equal(weathered["image"][:, :12], plain["image"][:, :12])
    assert torch.equal(weathered["image"][:, 84:], plain["image"][:, 84:])


def test_items_depend_on_seed_epoch_and_index_only(root: Path) -> None:
    a = WaterScenesDataset(root, "train", input_size=INPUT, augment=AugmentConfig(), seed=7)
    b = WaterScenesDataset(root, "train", input_size=INPUT, augment=AugmentConfig(), seed=7)
    other_seed = WaterScenesDataset(root, "train", input_size=INPUT, augment=AugmentConfig(), seed=8)
    for key in ((0, 0), (3, 2), (1, 0)):
        first, second = a[key], b[key]
        for field in ("image", "radar", "segmentation", "boxes", "classes"):
            assert torch.equal(first[field], second[field]), (key, field)
    assert not torch.equal(a[(0, 0)]["image"], a[(1, 0)]["image"])  # another epoch, another draw
    assert not torch.equal(a[(0, 0)]["image"], other_seed[(0, 0)]["image"])
    b.set_epoch(3)
    assert torch.equal(b[2]["image"], a[(3, 2)]["image"])


def batches_of(loader: torch.utils.data.DataLoader, epochs: int) -> list[list]:
    out = []
    for _ in range(epochs):
        out.append([(b.frame_ids, b.images.clone(), b.radar.clone(), [x.clone() for x in b.boxes]) for b in loader])
    return out


def assert_same_batches(a: list[list], b: list[list]) -> None:
    assert len(a) == len(b)
    for epoch_a, epoch_b in zip(a, b):
        assert [ids for ids, *_ in epoch_a] == [ids for ids, *_ in epoch_b]
        for (_, images_a, radar_a, boxes_a), (_, images_b, radar_b, boxes_b) in zip(epoch_a, epoch_b):
            assert torch.equal(images_a, images_b) and torch.equal(radar_a, radar_b)
            assert all(torch.equal(x, y) for x, y in zip(boxes_a, boxes_b))


def test_two_workers_give_the_batches_of_zero_workers(root: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT, augment=AugmentConfig(), seed=4)
    serial = batches_of(build_loader(dataset, batch_size=2, shuffle=True, workers=0, seed=4), epochs=2)
    parallel = batches_of(build_loader(dataset, batch_size=2, shuffle=True, workers=2, seed=4), epochs=2)
    assert_same_batches(serial, parallel)
    orders = [sum((ids for ids, *_ in epoch), []) for epoch in serial]
    assert sorted(orders[0]) == sorted(orders[1]) == [f"{i:05d}" for i in range(1, 7)]
    assert orders[0] != orders[1]  # reshuffled per epoch

    resumed = build_loader(dataset, batch_size=2, shuffle=True, workers=0, seed=4)
    resumed.sampler.set_epoch(1)
    assert_same_batches(batches_of(resumed, epochs=1), serial[1:])


def test_distributed_loader_shards_by_rank(root: Path, tmp_path: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT)
    with pytest.raises(RuntimeError, match="init_process_group"):
        build_loader(dataset, batch_size=2, shuffle=True, workers=0, seed=0, distributed=True)
    torch.distributed.init_process_group("gloo", init_method=f"file://{tmp_path / 'rendezvous'}", rank=0, world_size=1)
    try:
        loader = build_loader(dataset, batch_size=4, shuffle=True, workers=0, seed=0, distributed=True)
        epochs = [sum((batch.frame_ids for batch in loader), []) for _ in range(2)]
    finally:
        torch.distributed.destroy_process_group()
    assert sorted(epochs[0]) == sorted(epochs[1]) == [f"{i:05d}" for i in range(1, 7)]
    assert epochs[0] != epochs[1]  # the DistributedSampler got each epoch


def test_collate_and_batch_to(root: Path) -> None:
    dataset = WaterScenesDataset(root, "train", input_size=INPUT)
    batch = collate([dataset[0], dataset[4], dataset[5]])
    assert batch.images.shape == (3, 3, 96, 128) and batch.images.dtype == torch.uint8
    assert batch.radar.shape == (3, 4, 96, 128) and batch.segmentation.shape == (3, 96, 128)
    assert [len(b) for b in batch.boxes] == [3, 3, 3] and batch.frame_ids == ["00001", "00005", "00006"]
    assert batch.conditions[0] == {"time": "daytime", "weather": "rainy"}
    moved = batch.to("cpu")
    assert torch.equal(moved.radar, batch.radar) and len(moved) == 3
    small = WaterScenesDataset(root, "train", input_size=(64, 64))[0]
    with pytest.raises(ValueError, match="different input sizes"):
        collate([dataset[0], small])


def test_more_radar_frames_give_more_returns(root: Path) -> None:
    counts = [
        int((WaterScenesDataset(root, "val", input_size=INPUT, radar_frames=n)[0]["radar"] != 0).any(0).sum())
        for n in (1, 3, 5)
    ]
    assert counts[0] < counts[1] < counts[2], counts


def test_boxes_clipped_to_content_and_small_ones_dropped() -> None:
    boxes = np.array([[-10, 20, 30, 40], [100, 50, 200, 60], [5, 15, 6.5, 30], [50, 8, 60, 13]], float)
    clipped, classes = clip_boxes(boxes, np.array([0, 1, 2, 3]), (0, 12, 128, 84), min_size=2.0)
    np.testing.assert_array_equal(clipped, [[0, 20, 30, 40], [100, 50, 128, 60]])
    assert classes.tolist() == [0, 1]  # 1.5 px wide; 1 px left of a box mostly in the padding
    clipped, classes = clip_boxes(boxes, np.array([0, 1, 2, 3]), (0, 12, 128, 84), min_size=0.0)
    assert classes.tolist() == [0, 1, 2, 3]


def test_augmented_boxes_stay_inside_the_image_content(root: Path) -> None:
    strong = AugmentConfig(scale_range=(0.5, 2.0), translate=0.4)
    dataset = WaterScenesDataset(root, "train", input_size=INPUT, augment=strong, seed=1)
    for epoch in range(8):
        item = dataset[(epoch, 0)]
        boxes = item["boxes"]
        assert len(boxes) == len(item["classes"])
        if len(boxes):
            assert (boxes[:, 2] - boxes[:, 0] >= 2).all() and (boxes[:, 3] - boxes[:, 1] >= 2).all()
            assert (boxes[:, [0, 2]] >= 0).all() and (boxes[:, [0, 2]] <= INPUT[0]).all()
            assert (boxes[:, [1, 3]] >= 0).all() and (boxes[:, [1, 3]] <= INPUT[1]).all()
            # a kept box covers image content, not padding: its centre is not ignore in the mask
            cx, cy = ((boxes[:, 0] + boxes[:, 2]) / 2).long(), ((boxes[:, 1] + boxes[:, 3]) / 2).long()
            assert (item["segmentation"][cy, cx] != SEMANTIC_IGNORE).all()


def test_normalize_images_matches_the_formula() -> None:
    images = torch.randint(0, 256, (2, 3, 5, 7), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    expected = (images.double() / 255 - torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(3, 1, 1)) / torch.tensor(
        IMAGENET_STD, dtype=torch.float64
    ).view(3, 1, 1)
    result = normalize_images(images)
    assert result.dtype == torch.float32
    torch.testing.assert_close(result.double(), expected, atol=1e-6, rtol=0)
    with pytest.raises(TypeError, match="uint8"):
        normalize_images(images.float())


def test_bad_input_gets_a_clear_message(root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no split 'test': test.txt is missing"):
        WaterScenesDataset(root, "test")
    with pytest.raises(ValueError, match="input_size must be"):
        WaterScenesDataset(root, "train", input_size=(320.0, 320))
    with pytest.raises(ValueError, match="radar_frames must be 1, 3 or 5"):
        WaterScenesDataset(root, "train", radar_frames=2)
    with pytest.raises(ValueError, match="flip_p"):
        AugmentConfig(flip_p=1.5)
    with pytest.raises(ValueError, match="translate must be a finite number"):
        AugmentConfig.from_dict({"translate": "0.1"})
    with pytest.raises(ValueError, match="unknown keys"):
        AugmentConfig.from_dict({"flip": 0.5})
    assert AugmentConfig.from_dict(AugmentConfig(translate=0.2).to_dict()) == AugmentConfig(translate=0.2)

    broken = write_root(tmp_path / "broken", [(frame("00001"), "train"), (frame("00002"), "train")])
    (broken / "radar_5_frames" / "00002.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"00002 \(radar_5\)"):
        WaterScenesDataset(broken, "train", radar_frames=5)
    (broken / "image" / "00002.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    dataset = WaterScenesDataset(broken, "train", input_size=INPUT)
    assert dataset[0]["frame_id"] == "00001"
    with pytest.raises(FormatError, match=r"00002\.jpg.*frame '00002' of split 'train'"):
        dataset[1]
