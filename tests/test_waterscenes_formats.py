"""Per-file parsers and serialisers of WaterScenes (docs/reference.md), on hand-written files."""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.schema import RADAR_COLUMNS, SEMANTIC_CLASSES, Boxes, Calibration, RadarPoints

DOCUMENTED_HEADER = ",".join(RADAR_COLUMNS)


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def radar_row(seed: float) -> list[float]:
    return [1664246698.4413 + seed, 10 + seed, -0.5, 3.25, 1.5, 12.0, 0.6, 0.1, 9.9, 0.2, -0.3, 900.5, 540.25, 3, 7]


# --- radar CSV -------------------------------------------------------------------------------


def test_radar_documented_header_reads_every_column(tmp_path: Path) -> None:
    rows = [radar_row(0), radar_row(1)]
    path = write(tmp_path / "r.csv", DOCUMENTED_HEADER + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    points = formats.read_radar_csv(path)
    assert points.columns == RADAR_COLUMNS
    np.testing.assert_array_equal(points.data, np.array(rows))


def test_radar_variants_rcs_index_column_extras_and_missing_comp_height(tmp_path: Path) -> None:
    # pandas' to_csv(index=True): a leading unnamed index column; rcs for power; host_* extras;
    # comp_height absent; columns in a different order than documented
    columns = [c for c in RADAR_COLUMNS if c != "comp_height"]
    header = ["", "host_speed", *("rcs" if c == "power" else c for c in reversed(columns)), "host_yaw"]
    lines = [",".join(header)]
    expected = []
    for index in range(3):
        values = dict(zip(RADAR_COLUMNS, radar_row(index)))
        fields = [str(index), str(2.5 + index), *(str(values[c]) for c in reversed(columns)), str(-10.0 * index)]
        lines.append(",".join(fields))
        expected.append(values | {"host_speed": 2.5 + index, "host_yaw": -10.0 * index})
    points = formats.read_radar_csv(write(tmp_path / "r.csv", "\n".join(lines) + "\n"))
    assert points.columns == RADAR_COLUMNS + ("host_speed", "host_yaw")
    assert np.isnan(points["comp_height"]).all()
    for name in points.columns:
        if name != "comp_height":
            np.testing.assert_array_equal(points[name], [row[name] for row in expected], err_msg=name)


def test_radar_unnamed_pandas_index_and_empty_and_nan_fields(tmp_path: Path) -> None:
    header = "Unnamed: 0," + DOCUMENTED_HEADER
    row = radar_row(0)
    with_gaps = [str(v) for v in row]
    with_gaps[2], with_gaps[7] = "", "nan"  # doppler empty (pandas NaN), y spelled nan
    # a text index (pandas' index of a frame with string labels) is dropped, not parsed
    path = write(tmp_path / "r.csv", f"{header}\np0,{','.join(with_gaps)}\n")
    points = formats.read_radar_csv(path)
    assert math.isnan(points["doppler"][0]) and math.isnan(points["y"][0])
    assert points["range"][0] == row[1] and points["instance"][0] == row[-1]


def test_radar_header_only_is_zero_points(tmp_path: Path) -> None:
    points = formats.read_radar_csv(write(tmp_path / "r.csv", DOCUMENTED_HEADER + "\n"))
    assert len(points) == 0 and points.columns == RADAR_COLUMNS


def test_radar_round_trip_keeps_nan_and_extras(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    columns = RADAR_COLUMNS + ("host_speed", "host_yaw")
    data = rng.normal(size=(50, len(columns))) * 1000
    data[:, 0] = 1664246698.44130 + np.arange(50) * 0.05
    data[5, 9] = np.nan
    original = RadarPoints(data, columns)
    formats.write_radar_csv(tmp_path / "r.csv", original)
    back = formats.read_radar_csv(tmp_path / "r.csv")
    assert back.columns == columns
    np.testing.assert_array_equal(back.data, original.data)  # exact, NaN in place


def test_radar_truncated_row_names_the_line(tmp_path: Path) -> None:
    good = ",".join(map(str, radar_row(0)))
    path = write(tmp_path / "r.csv", f"{DOCUMENTED_HEADER}\n{good}\n{good}\n1664246698.5,10.0,3\n")
    with pytest.raises(FormatError) as caught:
        formats.read_radar_csv(path)
    assert caught.value.path == path
    assert "line 4" in caught.value.detail and "3 fields" in caught.value.detail
    assert str(caught.value).startswith(f"{path}: ")


def test_radar_text_field_named_and_problems_collected(tmp_path: Path) -> None:
    good = radar_row(0)
    bad = [str(v) for v in good]
    bad[6] = "abc"  # x
    lines = [DOCUMENTED_HEADER, ",".join(map(str, good)), ",".join(bad), "1,2", ",".join(map(str, radar_row(1)))]
    path = write(tmp_path / "r.csv", "\n".join(lines) + "\n")
    problems: list[FormatError] = []
    points = formats.read_radar_csv(path, problems=problems)
    assert len(points) == 2  # the two good rows survive
    np.testing.assert_array_equal(points["range"], [good[1], radar_row(1)[1]])
    assert [p.detail.split(":")[0] for p in problems] == ["line 3, column 'x'", "line 4"]
    assert "'abc' is not a number" in problems[0].detail


@pytest.mark.parametrize(
    "content,expected",
    [
        (b"", "empty file"),
        (b"1.0,2.0,3.0\n4.0,5.0,6.0\n", "expected a header"),
        (b"\xff\xd8\xff\xe0garbage\x00\x81", "byte offset"),
        (b"timestamp,range,,x\n1,2,3,4\n", "has no name"),
        (b"timestamp,rcs,power\n1,2,3\n", "appears twice"),
    ],
)
def test_radar_unreadable_files_explained(tmp_path: Path, content: bytes, expected: str) -> None:
    path = tmp_path / "r.csv"
    path.write_bytes(content)
    with pytest.raises(FormatError, match=expected):
        formats.read_radar_csv(path)


# --- calibration -----------------------------------------------------------------------------


def test_calib_reads_keys_then_numbers(tmp_path: Path) -> None:
    t = np.arange(16, dtype=float).reshape(4, 4)
    p = np.arange(12, dtype=float).reshape(3, 4) / 7
    text = f"T_radar2cam: {' '.join(map(repr, t.ravel().tolist()))}\nP2 {' '.join(map(repr, p.ravel().tolist()))}\n\n"
    calib = formats.read_calib(write(tmp_path / "c.txt", text))
    np.testing.assert_array_equal(calib.T_camera_radar, t)
    np.testing.assert_array_equal(calib.P, p)


def test_calib_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    original = Calibration(rng.normal(size=(4, 4)), rng.normal(size=(3, 4)) * 1000)
    formats.write_calib(tmp_path / "c.txt", original)
    back = formats.read_calib(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.T_camera_radar, original.T_camera_radar)
    np.testing.assert_array_equal(back.P, original.P)


@pytest.mark.parametrize(
    "text,expected",
    [
        ("T " + " 1" * 15 + "\nP" + " 1" * 12 + "\n", "line 1: 15 numbers after the key, expected 16"),
        ("T " + " 1" * 16 + "\nP" + " 1" * 11 + "\n", "line 2: 11 numbers after the key, expected 12"),
        ("T " + " 1" * 16 + "\n", "1 non-empty lines, expected 2"),
        ("T " + " 1" * 15 + " x\nP" + " 1" * 12 + "\n", "line 1, number 16: 'x' is not a number"),
    ],
)
def test_calib_wrong_counts_explained(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(FormatError, match=expected):
        formats.read_calib(write(tmp_path / "c.txt", text))


# --- detection labels ------------------------------------------------------------------------


def test_yolo_normalised_to_pixels(tmp_path: Path) -> None:
    path = write(tmp_path / "y.txt", "3 0.5 0.5 0.25 0.5\n\n0 0.1 0.2 0.2 0.1\n")
    boxes = formats.read_yolo(path, (64, 48))
    np.testing.assert_allclose(boxes.xyxy, [[24, 12, 40, 36], [0, 7.2, 12.8, 12.0]], atol=1e-4)
    assert boxes.classes.tolist() == [3, 0]
    assert formats.read_yolo(write(tmp_path / "e.txt", ""), (64, 48)).xyxy.shape == (0, 4)


@pytest.mark.parametrize(
    "line,expected",
    [
        ("9 0.5 0.5 0.1 0.1", "line 2: class id 9 out of range 0..6"),
        ("1.5 0.5 0.5 0.1 0.1", "class id 1.5 out of range"),
        ("1 0.5 0.5 0.1", "line 2: 4 values, expected 5"),
        ("1 0.5 nan 0.1 0.1", "line 2: non-finite"),
        ("1 0.5 0.5 -0.1 0.1", "must be positive"),
        ("1 0.5 0.5 0.1 wide", "line 2, h: 'wide' is not a number"),
    ],
)
def test_yolo_bad_lines_explained(tmp_path: Path, line: str, expected: str) -> None:
    path = write(tmp_path / "y.txt", f"0 0.5 0.5 0.1 0.1\n{line}\n")
    with pytest.raises(FormatError, match=expected):
        formats.read_yolo(path, (64, 48))


def test_yolo_round_trip(tmp_path: Path) -> None:
    boxes = Boxes(np.array([[1.5, 2.25, 30.0, 40.5], [10, 0, 64, 48]]), np.array([6, 2]))
    formats.write_yolo(tmp_path / "y.txt", boxes, (64, 48))
    back = formats.read_yolo(tmp_path / "y.txt", (64, 48))
    np.testing.assert_allclose(back.xyxy, boxes.xyxy, atol=1e-3)
    assert back.classes.tolist() == [6, 2]


VOC = """<annotation><filename>00001.jpg</filename><size><width>64</width><height>48</height></size>
<object><name>Ship</name><difficult>1</difficult><bndbox><xmin>4</xmin><ymin>5</ymin><xmax>30</xmax><ymax>40</ymax></bndbox></object>
<object><name>kayak</name><bndbox><xmin>10.5</xmin><ymin>1</ymin><xmax>12</xmax><ymax>9</ymax></bndbox></object>
</annotation>"""


def test_voc_xml_names_difficult_and_boxes(tmp_path: Path) -> None:
    boxes = formats.read_voc_xml(write(tmp_path / "a.xml", VOC))
    assert boxes.classes.tolist() == [3, 6]
    assert boxes.difficult.tolist() == [True, False]
    np.testing.assert_array_equal(boxes.xyxy, [[4, 5, 30, 40], [10.5, 1, 12, 9]])


@pytest.mark.parametrize(
    "text,expected",
    [
        (VOC.replace("kayak", "dog"), "object 2: unknown class 'dog'"),
        (VOC.replace("<xmax>30</xmax>", ""), "object 1: <xmax> missing"),
        (VOC.replace("</annotation>", ""), r"line \d+, column \d+: not well-formed"),
        (VOC.replace("<xmax>12</xmax>", "<xmax>2</xmax>"), "object 2: bndbox"),
    ],
)
def test_voc_xml_errors_explained(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(FormatError, match=expected):
        formats.read_voc_xml(write(tmp_path / "a.xml", text))


def test_voc_xml_round_trip(tmp_path: Path) -> None:
    boxes = Boxes(np.array([[1.2, 2.7, 30.0, 40.4]]), np.array([4]), np.array([True]))
    formats.write_voc_xml(tmp_path / "a.xml", boxes, (64, 48), "00001.jpg")
    back = formats.read_voc_xml(tmp_path / "a.xml")
    np.testing.assert_allclose(back.xyxy, boxes.xyxy, atol=0.5)
    assert back.classes.tolist() == [4] and back.difficult.tolist() == [True]


# --- class lists -----------------------------------------------------------------------------

ORDER = ("background", "water", "ship")


@pytest.mark.parametrize(
    "text",
    [
        "0 background\n1 water\n2 ship\n",
        "background\nwater\nship\n",
        "0: background\n1: water\n2: ship\n",
        "background 0\nwater 1\nship 2\n",
        "background,0\nwater,1\nship,2\n",
        "name,index\nbackground,0\nwater,1\nship,2\n",
        "2 ship\n0 _background_\n1 Water\n255 ignore\n",
        "# WaterScenes\n0\tbackground\n1\twater\n2\tship\n",
        "background 0 0 0\nwater 128 0 0\nship 0 128 0\n",
        "{'background': 0, 'water': 1, 'ship': 2}",
        '{0: "background", 1: "water", 2: "ship"}',
        '["background", "water", "ship"]',
    ],
)
def test_label_mapping_variants(tmp_path: Path, text: str) -> None:
    assert formats.read_label_mapping(write(tmp_path / "label_mapping.txt", text)) == ORDER


def test_label_mapping_missing_or_empty_falls_back(tmp_path: Path) -> None:
    assert formats.read_label_mapping(tmp_path / "absent.txt") == SEMANTIC_CLASSES
    assert formats.read_label_mapping(write(tmp_path / "empty.txt", "\n")) == SEMANTIC_CLASSES


@pytest.mark.parametrize(
    "text,expected",
    [
        ("0 background\n2 ship\n", "index 1 is missing"),
        ("0 background\n0 ship\n", "index 0 given twice"),
        ("0 background\nship\nwater\n", "line 2: some lines give an index"),
        ("{'background': 'zero'}", "is not an index and a name"),
    ],
)
def test_label_mapping_ambiguous_is_an_error(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(FormatError, match=expected):
        formats.read_label_mapping(write(tmp_path / "label_mapping.txt", text))


# --- images and masks ------------------------------------------------------------------------


def test_image_size_from_headers(tmp_path: Path) -> None:
    image = np.zeros((48, 64, 3), np.uint8)
    for suffix in (".jpg", ".png"):
        path = tmp_path / f"i{suffix}"
        path.write_bytes(cv2.imencode(suffix, image)[1].tobytes())
        assert formats.image_size_of(path) == (64, 48)
        assert formats.verify_image(path) == (64, 48)
        assert formats.read_image(path).shape == (48, 64, 3)


def test_garbage_and_truncated_images_explained(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    for read in (formats.image_size_of, formats.read_image, formats.verify_image):
        with pytest.raises(FormatError, match="not a JPEG or PNG"):
            read(garbage)
    jpeg = cv2.imencode(".jpg", np.full((48, 64, 3), 90, np.uint8))[1].tobytes()
    truncated = tmp_path / "truncated.jpg"
    truncated.write_bytes(jpeg[: len(jpeg) * 2 // 3])
    assert formats.image_size_of(truncated) == (64, 48)  # the header survives ...
    with pytest.raises(FormatError, match="no end marker"):  # ... the pixels do not
        formats.read_image(truncated)


def palette_png(indices: np.ndarray, bit_depth: int, palette: np.ndarray) -> bytes:
    """A palette PNG packed at ``bit_depth`` bits per pixel, as PIL writes small palettes."""
    height, width = indices.shape
    per_byte = 8 // bit_depth
    padded = np.zeros((height, -(-width // per_byte) * per_byte), np.uint8)
    padded[:, :width] = indices
    groups = padded.reshape(height, -1, per_byte)
    shifts = (8 - bit_depth * (np.arange(per_byte) + 1)).astype(np.uint8)
    packed = (groups << shifts).sum(axis=2).astype(np.uint8)
    raw = np.concatenate([np.zeros((height, 1), np.uint8), packed], axis=1).tobytes()

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    return b"".join([
        b"\x89PNG\r\n\x1a\n",
        chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bit_depth, 3, 0, 0, 0)),
        chunk(b"PLTE", palette.tobytes()),
        chunk(b"tRNS", bytes([0] + [255] * (len(palette) - 1))),
        chunk(b"IDAT", zlib.compress(raw)),
        chunk(b"IEND", b""),
    ])


@pytest.mark.parametrize("bit_depth", [4, 8])
def test_palette_mask_gives_indices_not_colours(tmp_path: Path, bit_depth: int) -> None:
    indices = np.random.default_rng(2).integers(0, 3, (48, 63)).astype(np.uint8)
    colours = np.array([[0, 0, 0], [200, 10, 10], [10, 200, 30]], np.uint8)
    path = tmp_path / "m.png"
    path.write_bytes(palette_png(indices, bit_depth, colours))
    assert cv2.imread(str(path), cv2.IMREAD_COLOR).max() == 200  # OpenCV alone gives colours
    np.testing.assert_array_equal(formats.read_mask(path), indices)


def test_written_palette_png_reads_back(tmp_path: Path) -> None:
    indices = np.random.default_rng(4).integers(0, 2, (48, 64)).astype(np.uint8)
    formats.write_palette_png(tmp_path / "m.png", indices)
    np.testing.assert_array_equal(formats.read_mask(tmp_path / "m.png"), indices)
    colours = cv2.imread(str(tmp_path / "m.png"))[:, :, ::-1]
    np.testing.assert_array_equal(colours[indices == 1][0], [128, 0, 0])  # labelme's palette: 1 is dark red


def test_grey_and_colour_masks(tmp_path: Path) -> None:
    grey = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) % 9
    cv2.imwrite(str(tmp_path / "g.png"), grey.astype(np.uint8))
    np.testing.assert_array_equal(formats.read_mask(tmp_path / "g.png"), grey)
    cv2.imwrite(str(tmp_path / "g3.png"), np.repeat(grey.astype(np.uint8)[:, :, None], 3, axis=2))
    np.testing.assert_array_equal(formats.read_mask(tmp_path / "g3.png"), grey)
    colour = np.zeros((48, 64, 3), np.uint8)
    colour[:, :, 2] = 128
    cv2.imwrite(str(tmp_path / "c.png"), colour)
    with pytest.raises(FormatError, match="colour image"):
        formats.read_mask(tmp_path / "c.png")


# --- splits and conditions -------------------------------------------------------------------


def test_split_lines_ids_paths_and_timestamps(tmp_path: Path) -> None:
    text = "00001\nimage/00002.jpg\n\n/data/WaterScenes/image/1664246698.44130.jpg 12\n1664246698.54130\n  00003.JPG  \n"
    path = write(tmp_path / "train.txt", text)
    assert formats.read_split(path) == ["00001", "00002", "1664246698.44130", "1664246698.54130", "00003"]
    assert [n for n, _ in formats.read_split_lines(path)] == [1, 2, 4, 5, 6]


def test_information_list_rows_and_bad_rows(tmp_path: Path) -> None:
    text = "id,time,Lighting,weather\n00001,daytime, dim ,sunny\n00002,night\n00001,night,normal,rainy\n3,night,normal,snowy\n"
    path = write(tmp_path / "information_list.csv", text)
    with pytest.raises(FormatError, match="line 3: 2 fields"):
        formats.read_information_list(path)
    problems: list[FormatError] = []
    rows = formats.read_information_list(path, problems=problems)
    assert rows == {
        "00001": {"time": "daytime", "lighting": "dim", "weather": "sunny"},
        "3": {"time": "night", "lighting": "normal", "weather": "snowy"},
    }
    assert [p.detail.split(":")[0] for p in problems] == ["line 3", "line 4"]
    assert "already listed on line 2" in problems[1].detail
