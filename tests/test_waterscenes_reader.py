"""WaterScenes reader: on data the writer produced (every field round trips) and on hand-written
roots of each variant the real releases show (docs/reference.md, "WaterScenes on disk")."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import write_root

from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.reader import WaterScenes
from edge_runtime.waterscenes.schema import (
    RADAR_COLUMNS,
    SEMANTIC_CLASSES,
    SEMANTIC_IGNORE,
    Boxes,
    Calibration,
    RadarPoints,
    Sample,
)
from edge_runtime.waterscenes.writer import WaterScenesWriter

WIDTH, HEIGHT = 64, 48


def make_sample(frame_id: str, seed: int, *, masks: bool = True) -> Sample:
    """A small frame with every field set; a smooth image so JPEG keeps it close."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    image = np.stack([xx * 4, yy * 5, np.full_like(xx, 40 * (seed % 5))], axis=2).astype(np.uint8)

    def radar(n: int, extras: bool) -> RadarPoints:
        values = {name: rng.normal(size=n) * 10 for name in RADAR_COLUMNS}
        values["timestamp"] = np.full(n, 1664246698.4413 + seed)
        values["label"] = rng.integers(-1, 7, n).astype(float)
        if extras:
            values |= {"host_speed": rng.normal(size=n), "host_yaw": rng.normal(size=n)}
        return RadarPoints.from_columns(**values)

    semantic = rng.integers(0, len(SEMANTIC_CLASSES), (HEIGHT, WIDTH)).astype(np.uint8)
    semantic[:2, :2] = SEMANTIC_IGNORE
    return Sample(
        frame_id=frame_id,
        image=image,
        radar=radar(int(rng.integers(5, 30)), extras=True),
        calib=Calibration(np.eye(4) + rng.normal(size=(4, 4)) * np.r_[1, 1, 1, 0][:, None], rng.normal(size=(3, 4))),
        boxes=Boxes(
            np.array([[1.0, 2.0, 20.5, 30.25], [30.0, 10.0, 63.0, 47.0]]),
            np.array([seed % 7, 6]),
            np.array([False, True]),
        ),
        timestamp=1664246698.4413 + seed,
        semantic=semantic if masks else None,
        free_space=(rng.random((HEIGHT, WIDTH)) > 0.5).astype(np.uint8) if masks else None,
        waterline=(rng.random((HEIGHT, WIDTH)) > 0.8).astype(np.uint8) if masks else None,
        radar_accumulated={3: radar(40, extras=True), 5: radar(70, extras=False)},
        conditions={"time": "night", "lighting": "dim", "weather": "rainy", "waterway": "canal", "camera": f"cam{seed}"},
    )


def assert_same_frame(loaded: Sample, original: Sample) -> None:
    assert loaded.frame_id == original.frame_id
    assert loaded.image.shape == original.image.shape
    assert np.abs(loaded.image.astype(int) - original.image).mean() < 2.0  # JPEG
    assert loaded.radar.columns == original.radar.columns
    np.testing.assert_array_equal(loaded.radar.data, original.radar.data)
    np.testing.assert_array_equal(loaded.calib.T_camera_radar, original.calib.T_camera_radar)
    np.testing.assert_array_equal(loaded.calib.P, original.calib.P)
    np.testing.assert_allclose(loaded.boxes.xyxy, original.boxes.xyxy, atol=1e-3)
    assert loaded.boxes.classes.tolist() == original.boxes.classes.tolist()
    assert loaded.boxes.difficult.tolist() == original.boxes.difficult.tolist()
    assert loaded.timestamp == original.timestamp
    for kind in ("semantic", "free_space", "waterline"):
        expected = getattr(original, kind)
        if expected is None:
            assert getattr(loaded, kind) is None, kind
        else:
            np.testing.assert_array_equal(getattr(loaded, kind), expected, err_msg=kind)
    assert loaded.conditions == original.conditions


@pytest.fixture()
def written(tmp_path: Path) -> tuple[Path, list[Sample]]:
    samples = [make_sample("00002", 2), make_sample("00010", 10, masks=False), make_sample("00001", 1)]
    # a file order of the classes unlike SEMANTIC_CLASSES, so the reader must remap
    root = write_root(tmp_path / "ws", zip(samples, ("train", "val", "train")), semantic_classes=SEMANTIC_CLASSES[::-1])
    return root, samples


def test_round_trip_every_field(written: tuple[Path, list[Sample]]) -> None:
    root, samples = written
    dataset = WaterScenes(root)
    assert len(dataset) == 3
    assert dataset.ids() == ["00001", "00002", "00010"]
    assert dataset.splits == {"train": ["00002", "00001"], "val": ["00010"]}
    assert dataset.ids("train") == ["00002", "00001"]
    assert dataset.semantic_classes == SEMANTIC_CLASSES[::-1]
    for sample in samples:
        loaded = dataset.load(sample.frame_id)
        assert_same_frame(loaded, sample)
        assert loaded.radar_accumulated == {}
        for frames in (3, 5):
            accumulated = dataset.load(sample.frame_id, radar_frames=frames).radar_accumulated
            assert list(accumulated) == [frames]
            assert accumulated[frames].columns == sample.radar_accumulated[frames].columns
            np.testing.assert_array_equal(accumulated[frames].data, sample.radar_accumulated[frames].data)


def test_written_layout_matches_the_documented_one(written: tuple[Path, list[Sample]]) -> None:
    root, _ = written
    for relative in [
        "image/00001.jpg", "radar/00001.csv", "radar_3_frames/00001.csv", "radar_5_frames/00001.csv",
        "calib/00001.txt", "detection/yolo/00001.txt", "detection/xml/00001.xml",
        "semantic/SegmentationClass/00001.png", "semantic/label_mapping.txt",
        "free_space/SegmentationClassPNG/00001.png", "free_space/class_names.txt",
        "waterline/SegmentationClass/00001.png", "information_list.csv", "train.txt", "val.txt",
    ]:
        assert (root / relative).is_file(), relative
    assert not (root / "test.txt").exists()
    assert not (root / "semantic/SegmentationClass/00010.png").exists()  # no mask: no file
    assert formats.read_class_names(root / "free_space/class_names.txt")[0] == "background"
    assert formats.read_mask(root / "waterline/SegmentationClass/00001.png").max() == 1  # 0/1, not 0/255


def test_without_image_and_unknown_frame(written: tuple[Path, list[Sample]]) -> None:
    dataset = WaterScenes(written[0])
    sample = dataset.load("00001", with_image=False)
    assert sample.image_size == (WIDTH, HEIGHT) and not sample.image.any()
    np.testing.assert_allclose(sample.boxes.xyxy, written[1][2].boxes.xyxy, atol=1e-3)
    with pytest.raises(KeyError, match="no frame '99999'"):
        dataset.load("99999")
    with pytest.raises(ValueError, match="1, 3 or 5"):
        dataset.load_radar("00001", 2)
    with pytest.raises(KeyError, match="test.txt is missing"):
        dataset.ids("test")


def test_voc_xml_when_yolo_is_absent(written: tuple[Path, list[Sample]]) -> None:
    root, samples = written
    (root / "detection/yolo/00002.txt").unlink()
    boxes = WaterScenes(root).load("00002").boxes
    np.testing.assert_allclose(boxes.xyxy, samples[0].boxes.xyxy, atol=0.5)  # xml holds whole pixels
    assert boxes.difficult.tolist() == [False, True]
    (root / "detection/xml/00002.xml").unlink()
    assert len(WaterScenes(root).load("00002").boxes) == 0


def test_missing_required_file_is_named(written: tuple[Path, list[Sample]]) -> None:
    root, _ = written
    (root / "calib/00001.txt").unlink()
    with pytest.raises(FormatError, match=r"calib/00001\.txt: file missing"):
        WaterScenes(root).load("00001")


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such folder"):
        WaterScenes(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no image/ folder"):
        WaterScenes(tmp_path)


# --- hand-written roots in the shapes of the real releases -----------------------------------


def hand_written_root(root: Path, frame_ids: list[str]) -> None:
    """Files as the real releases have them, none written by our writer."""
    for folder in ("image", "radar", "radar_5_frames", "calib", "detection/xml", "semantic/SegmentationClass"):
        (root / folder).mkdir(parents=True)
    for index, frame_id in enumerate(frame_ids):
        cv2.imwrite(str(root / f"image/{frame_id}.jpg"), np.full((HEIGHT, WIDTH, 3), 100, np.uint8))
        # pandas-written: leading index column, rcs instead of power, host_* extras
        (root / f"radar/{frame_id}.csv").write_text(
            ",timestamp,range,doppler,azimuth,elevation,rcs,x,y,z,comp_height,comp_velocity,u,v,label,instance,host_speed,host_yaw\n"
            f"0,{frame_id if '.' in frame_id else 100.5},12.5,0.1,2,1,33,0.4,0.1,12.4,1.2,0.0,30,20,-1,0,1.5,90\n"
            f"1,{frame_id if '.' in frame_id else 100.5},20.0,0.2,3,2,20,1.0,0.3,19.9,1.4,0.1,35,22,3,1,1.5,90\n"
        )
        # radar_5_frames without comp_height (and without labels: none are promised)
        (root / f"radar_5_frames/{frame_id}.csv").write_text(
            "timestamp,range,doppler,azimuth,elevation,power,x,y,z,comp_velocity,u,v\n"
            + "".join(f"100.{k},10,0,0,0,5,0,0,10,0,32,24\n" for k in range(index + 3))
        )
        (root / f"calib/{frame_id}.txt").write_text(
            "T_camera_radar: " + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1"])
            + "\nP: 50 0 32 0 0 50 24 0 0 0 1 0\n"
        )
        (root / f"detection/xml/{frame_id}.xml").write_text(
            "<annotation><object><name>buoy</name><difficult>0</difficult>"
            "<bndbox><xmin>5</xmin><ymin>6</ymin><xmax>15</xmax><ymax>20</ymax></bndbox></object></annotation>"
        )
    mask = np.zeros((HEIGHT, WIDTH), np.uint8)
    mask[HEIGHT // 2 :] = 2  # file value 2 is water in the mapping below
    mask[0, :4] = [1, 3, 9, 200]  # ship, class 3 unknown to us, values past the mapping
    cv2.imwrite(str(root / f"semantic/SegmentationClass/{frame_ids[0]}.png"), mask)


def test_timestamp_ids_pandas_radar_and_label_mapping_variant(tmp_path: Path) -> None:
    ids = ["1664246698.44130", "1664246698.54130", "1664246699.04130"]
    hand_written_root(tmp_path, ids)
    (tmp_path / "semantic/label_mapping.txt").write_text("0: _background_\n1: Ship\n2: water\n3: sky\n")
    (tmp_path / "train.txt").write_text("image/1664246698.54130.jpg\n\n/abs/path/image/1664246698.44130.jpg\n")
    (tmp_path / "val.txt").write_text("1664246699.04130\n")
    dataset = WaterScenes(tmp_path)
    assert dataset.ids() == ids
    assert dataset.ids("train") == ["1664246698.54130", "1664246698.44130"]
    assert dataset.ids("val") == ["1664246699.04130"]
    assert dataset.semantic_classes == ("background", "ship", "water", "sky")

    sample = dataset.load(ids[0], radar_frames=5)
    assert sample.radar.columns == RADAR_COLUMNS + ("host_speed", "host_yaw")
    np.testing.assert_array_equal(sample.radar["power"], [33, 20])
    np.testing.assert_array_equal(sample.radar["host_yaw"], [90, 90])
    assert sample.timestamp == 1664246698.4413  # the radar's timestamp column
    accumulated = sample.radar_accumulated[5]
    assert len(accumulated) == 3 and np.isnan(accumulated["comp_height"]).all()
    assert np.isnan(accumulated["label"]).all()
    assert sample.boxes.classes.tolist() == [1]  # VOC, YOLO absent
    np.testing.assert_array_equal(sample.boxes.xyxy, [[5, 6, 15, 20]])
    water = SEMANTIC_CLASSES.index("water")
    assert (sample.semantic[HEIGHT // 2 :] == water).all() and (sample.semantic[1:HEIGHT // 2] == 0).all()
    assert sample.semantic[0, :4].tolist() == [SEMANTIC_CLASSES.index("ship"), SEMANTIC_IGNORE, SEMANTIC_IGNORE, SEMANTIC_IGNORE]
    assert sample.free_space is None and sample.waterline is None  # not labelled
    assert dataset.load(ids[1]).semantic is None
    assert dataset.conditions(ids[0]) == {}  # no information_list.csv


def test_five_digit_ids_with_pandas_information_list(tmp_path: Path) -> None:
    ids = ["00001", "00002", "00010"]
    hand_written_root(tmp_path, ids)
    # pandas read the ids as integers and wrote them back without their zeros
    (tmp_path / "information_list.csv").write_text(
        ",id,time,lighting,weather,waterway\n0,1,daytime,normal,sunny,river\n1,10,night,dim,rainy,\n"
    )
    (tmp_path / "test.txt").write_text("00010 extra tokens ignored\n00002\n")
    dataset = WaterScenes(tmp_path)
    assert dataset.ids() == ids and dataset.ids("test") == ["00010", "00002"]
    assert dataset.conditions("00001") == {"time": "daytime", "lighting": "normal", "weather": "sunny", "waterway": "river"}
    assert dataset.conditions("00010") == {"time": "night", "lighting": "dim", "weather": "rainy"}
    assert dataset.conditions("00002") == {}
    sample = dataset.load("00010")
    assert sample.timestamp == 100.5 and sample.conditions["time"] == "night"
    # the default class order applies without label_mapping.txt: file value 2 is buoy
    assert dataset.semantic_classes == SEMANTIC_CLASSES
    assert (dataset.load("00001").semantic[HEIGHT // 2 :] == SEMANTIC_CLASSES.index("buoy")).all()


def test_split_naming_a_missing_frame_is_left_out(tmp_path: Path) -> None:
    hand_written_root(tmp_path, ["00001", "00002"])
    (tmp_path / "train.txt").write_text("00001\n00007\n00002\n00001\n")
    dataset = WaterScenes(tmp_path)
    assert dataset.splits["train"] == ["00001", "00007", "00002", "00001"]  # as written
    assert dataset.ids("train") == ["00001", "00002"]  # only frames that exist, once


def test_free_space_palette_values_become_binary(tmp_path: Path) -> None:
    hand_written_root(tmp_path, ["00001"])
    labels = np.zeros((HEIGHT, WIDTH), np.uint8)
    labels[20:] = 1
    labels[0, 0] = 255  # labelme2voc's __ignore__
    (tmp_path / "free_space/SegmentationClassPNG").mkdir(parents=True)
    formats.write_palette_png(tmp_path / "free_space/SegmentationClassPNG/00001.png", labels)
    free_space = WaterScenes(tmp_path).load("00001").free_space
    assert free_space[20:].all() and not free_space[1:20].any() and free_space[0, 0] == SEMANTIC_IGNORE


def test_mask_of_the_wrong_size_is_an_error(tmp_path: Path) -> None:
    hand_written_root(tmp_path, ["00001"])
    cv2.imwrite(str(tmp_path / "semantic/SegmentationClass/00001.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(FormatError, match="mask is 10x10 but the image is 64x48"):
        WaterScenes(tmp_path).load("00001")


def test_writer_rejects_what_the_reader_could_not_read(tmp_path: Path) -> None:
    sample = make_sample("00001", 1)
    with pytest.raises(ValueError, match="distinct names"):
        WaterScenesWriter(tmp_path, semantic_classes=("background", "sky"))
    with WaterScenesWriter(tmp_path) as writer:
        with pytest.raises(ValueError, match="cannot be a file name"):
            writer.write(make_sample("../00001", 1))
        with pytest.raises(ValueError, match="split must be one of"):
            writer.write(sample, "training")
        sample.radar_accumulated[4] = sample.radar
        with pytest.raises(ValueError, match="only 3 and 5"):
            writer.write(sample)
    with pytest.raises(ValueError, match="closed"):
        writer.write(make_sample("00002", 2))


def test_writer_adds_to_an_existing_root(written: tuple[Path, list[Sample]]) -> None:
    root, samples = written
    with pytest.raises(ValueError, match="another semantic class order"):
        WaterScenesWriter(root)  # the masks already there would be misread
    with WaterScenesWriter(root, semantic_classes=SEMANTIC_CLASSES[::-1]) as writer:
        writer.write(samples[0], "test")
    dataset = WaterScenes(root)
    assert dataset.splits == {"train": ["00001"], "val": ["00010"], "test": ["00002"]}  # 00002 moved
    assert dataset.ids() == ["00001", "00002", "00010"]
    assert_same_frame(dataset.load("00001"), samples[2])


def test_only_the_asked_masks_are_decoded(written: tuple[Path, list[Sample]]) -> None:
    root, samples = written
    scenes = WaterScenes(root)
    full = scenes.load(samples[0].frame_id)
    only_semantic = scenes.load(samples[0].frame_id, masks=("semantic",))
    assert full.free_space is not None and full.waterline is not None
    assert only_semantic.free_space is None and only_semantic.waterline is None
    np.testing.assert_array_equal(only_semantic.semantic, full.semantic)
    with pytest.raises(ValueError, match="unknown mask kind"):
        scenes.load(samples[0].frame_id, masks=("lidar",))
