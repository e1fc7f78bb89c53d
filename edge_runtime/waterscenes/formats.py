"""Parsers and serialisers for each file kind of a WaterScenes dataset (its layout:
docs/reference.md, "WaterScenes on disk").

One function per file kind, numpy + OpenCV + stdlib only, because the runtime's replay driver
reads recordings with these too. Every parser raises ``FormatError`` naming the file and the line,
column or field at fault, so a bad file can be fixed instead of guessed at. Parsers of multi-row
files take an optional ``problems`` list: given one, bad rows are recorded there and skipped
(how ``usv-train dataset check`` lists them all); without one, the first bad row raises.
"""

from __future__ import annotations

import ast
import csv
import re
import struct
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from edge_runtime.waterscenes.schema import (
    DETECTION_CLASSES,
    RADAR_COLUMNS,
    SEMANTIC_CLASSES,
    Boxes,
    Calibration,
    RadarPoints,
)

# File name suffixes stripped from split lines; anything else (".44130") is part of a timestamp id.
FRAME_FILE_SUFFIXES = (".jpg", ".jpeg", ".png", ".csv", ".txt", ".xml", ".json")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"
# SOF markers carry the frame size; C4 (DHT), C8 (JPG) and CC (DAC) share the range but do not.
JPEG_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
RADAR_COLUMN_ALIASES = {"rcs": "power"}
IGNORED_MAPPING_INDEX = 255  # "255 ignore" (or a negative index) names no class: ignore is implicit


class FormatError(ValueError):
    """A file that does not follow the format; ``detail`` names the line, column or field."""

    def __init__(self, path: str | Path, detail: str) -> None:
        super().__init__(f"{path}: {detail}")
        self.path = Path(path)
        self.detail = detail


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FormatError(path, "file missing") from None
    except OSError as error:
        raise FormatError(path, f"cannot read: {error.strerror or error}") from None


def _read_text(path: Path) -> str:
    data = _read_bytes(path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise FormatError(path, f"byte offset {error.start}: not UTF-8 text (binary or corrupted file?)") from None


def format_number(value: float) -> str:
    """Shortest text that reads back to the same float; integral values without '.0'; NaN empty."""
    if value != value:
        return ""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _parse_number(path: Path, token: str, where: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise FormatError(path, f"{where}: {token!r} is not a number") from None


# --- radar CSV -------------------------------------------------------------------------------


def _radar_header(path: Path, header: list[str], line_no: int) -> list[tuple[int, str]]:
    """(field index, column name) of every kept column: unnamed index columns dropped, aliases applied."""
    names = [RADAR_COLUMN_ALIASES.get(n.strip().lower(), n.strip().lower()) for n in header]
    if names and all(_is_number(n) for n in names):
        raise FormatError(
            path, f"line {line_no}: expected a header naming the columns, found numbers; "
            f"add the line `{','.join(RADAR_COLUMNS)}` first"
        )
    kept: list[tuple[int, str]] = []
    for index, name in enumerate(names):
        unnamed = _is_unnamed(name)
        if unnamed and index in (0, len(names) - 1):
            continue  # pandas' index column, or a trailing comma
        if unnamed:
            raise FormatError(path, f"line {line_no}: header column {index + 1} has no name")
        if any(name == other for _, other in kept):
            raise FormatError(path, f"line {line_no}: column {name!r} appears twice in the header")
        kept.append((index, name))
    return kept


def _is_unnamed(column: str) -> bool:
    """pandas writes its index as a column named '' (and reads it back as 'Unnamed: 0')."""
    return column == "" or re.fullmatch(r"unnamed: ?\d+", column) is not None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_radar_csv(path: str | Path, *, problems: list[FormatError] | None = None) -> RadarPoints:
    """Read a radar CSV by its header: columns come out in ``RADAR_COLUMNS`` order, extras after.

    ``rcs`` is read as ``power``; a leading unnamed index column is dropped; a documented column
    the file lacks (e.g. ``comp_height`` in some radar_5_frames files) and an empty field are NaN.
    """
    path = Path(path)
    lines = _read_text(path).splitlines()
    header_at = next((i for i, line in enumerate(lines) if line.strip()), None)
    if header_at is None:
        raise FormatError(path, f"empty file: expected a header line such as `{','.join(RADAR_COLUMNS)}`")
    header = next(csv.reader([lines[header_at]]))
    kept = _radar_header(path, header, header_at + 1)
    body = lines[header_at + 1 :]
    values = _radar_values_fast(body, len(header))
    if values is None:
        values = _radar_values_checked(path, body, header, {i for i, _ in kept}, header_at + 2, problems)
    extras = tuple(name for _, name in kept if name not in RADAR_COLUMNS)
    columns = RADAR_COLUMNS + extras
    data = np.full((len(values), len(columns)), np.nan, np.float64)
    for field_index, name in kept:
        data[:, columns.index(name)] = values[:, field_index]
    return RadarPoints(data, columns)


def _radar_values_fast(body: list[str], width: int) -> np.ndarray | None:
    """All rows at C speed, or None when any row needs the line-by-line parser to explain it."""
    if not any(line.strip() for line in body):
        return np.zeros((0, width), np.float64)
    try:
        values = np.loadtxt(body, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    return values if values.shape[1] == width else None


def _radar_values_checked(
    path: Path,
    body: list[str],
    header: list[str],
    kept: set[int],
    first_line: int,
    problems: list[FormatError] | None,
) -> np.ndarray:
    """Row by row, naming the line and column of each fault; dropped columns are not parsed."""
    rows: list[list[float]] = []
    reader = csv.reader(body)
    for fields in reader:
        line_no = first_line + reader.line_num - 1
        if not fields or all(not f.strip() for f in fields):
            continue
        try:
            if len(fields) != len(header):
                raise FormatError(
                    path, f"line {line_no}: {len(fields)} fields but the header names {len(header)} "
                    "(truncated or merged row?)"
                )
            rows.append([
                float("nan") if i not in kept or not token.strip()
                else _parse_number(path, token, f"line {line_no}, column {header[i].strip() or i + 1!r}")
                for i, token in enumerate(fields)
            ])
        except FormatError as error:
            if problems is None:
                raise
            problems.append(error)
    return np.array(rows, np.float64).reshape(-1, len(header))


def write_radar_csv(path: str | Path, points: RadarPoints) -> None:
    """Documented column order, then the extras; NaN as an empty field (as pandas writes it)."""
    lines = [",".join(points.columns)]
    lines += [",".join(format_number(v) for v in row) for row in points.data.tolist()]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# --- calibration ------------------------------------------------------------------------------


def read_calib(path: str | Path) -> Calibration:
    """Two lines, each a key token (ignored) then numbers: 16 for T_camera_radar, 12 for P."""
    path = Path(path)
    lines = [(n, line.split()) for n, line in enumerate(_read_text(path).splitlines(), 1) if line.strip()]
    if len(lines) != 2:
        raise FormatError(
            path, f"{len(lines)} non-empty lines, expected 2 (`key` + 16 numbers of T_camera_radar, "
            "`key` + 12 numbers of P)"
        )
    matrices = []
    for (line_no, tokens), (name, count) in zip(lines, (("T_camera_radar", 16), ("P", 12))):
        numbers = tokens[1:]
        if len(numbers) != count:
            raise FormatError(
                path, f"line {line_no}: {len(numbers)} numbers after the key, expected {count} ({name})"
            )
        values = [_parse_number(path, t, f"line {line_no}, number {i + 1}") for i, t in enumerate(numbers)]
        if not np.isfinite(values).all():
            raise FormatError(path, f"line {line_no}: {name} holds a non-finite number")
        matrices.append(values)
    return Calibration(T_camera_radar=np.array(matrices[0]), P=np.array(matrices[1]))


def write_calib(path: str | Path, calib: Calibration) -> None:
    rows = (("T_camera_radar:", calib.T_camera_radar), ("P:", calib.P))
    text = "".join(f"{key} {' '.join(format_number(v) for v in m.ravel().tolist())}\n" for key, m in rows)
    Path(path).write_text(text, encoding="utf-8")


# --- detection labels -------------------------------------------------------------------------


def _class_index(path: Path, token: str, where: str) -> int:
    value = _parse_number(path, token, where)
    if not value.is_integer() or not 0 <= value < len(DETECTION_CLASSES):
        raise FormatError(
            path, f"{where}: class id {token} out of range 0..{len(DETECTION_CLASSES) - 1} "
            f"({', '.join(f'{i} {n}' for i, n in enumerate(DETECTION_CLASSES))})"
        )
    return int(value)


def read_yolo(path: str | Path, image_size: tuple[int, int]) -> Boxes:
    """`cls cx cy w h` per line, normalised to the image; returned as pixel x1 y1 x2 y2."""
    path = Path(path)
    width, height = image_size
    boxes, classes = [], []
    for line_no, line in enumerate(_read_text(path).splitlines(), 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 5:
            raise FormatError(path, f"line {line_no}: {len(tokens)} values, expected 5 (cls cx cy w h)")
        classes.append(_class_index(path, tokens[0], f"line {line_no}"))
        cx, cy, w, h = (
            _parse_number(path, token, f"line {line_no}, {name}")
            for token, name in zip(tokens[1:], ("cx", "cy", "w", "h"))
        )
        if not np.isfinite([cx, cy, w, h]).all():
            raise FormatError(path, f"line {line_no}: non-finite box value")
        if w <= 0 or h <= 0:
            raise FormatError(path, f"line {line_no}: box width {w} / height {h} must be positive")
        boxes.append([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
    if not boxes:
        return Boxes.empty()
    return Boxes(np.array(boxes), np.array(classes))


def write_yolo(path: str | Path, boxes: Boxes, image_size: tuple[int, int]) -> None:
    width, height = image_size
    lines = []
    for (x1, y1, x2, y2), cls in zip(boxes.xyxy.astype(np.float64).tolist(), boxes.classes.tolist()):
        cx, cy, w, h = (x1 + x2) / 2 / width, (y1 + y2) / 2 / height, (x2 - x1) / width, (y2 - y1) / height
        lines.append(f"{cls} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}\n")
    Path(path).write_text("".join(lines), encoding="utf-8")


def _xml_text(path: Path, element: ET.Element, tag: str, where: str) -> str:
    child = element.find(tag)
    if child is None or child.text is None or not child.text.strip():
        raise FormatError(path, f"{where}: <{tag}> missing or empty")
    return child.text.strip()


def read_voc_xml(path: str | Path) -> Boxes:
    """VOC annotation: each <object> has <name> (a detection class name), <difficult>, <bndbox>."""
    path = Path(path)
    try:
        root = ET.fromstring(_read_bytes(path))
    except ET.ParseError as error:
        line, column = error.position
        raise FormatError(path, f"line {line}, column {column}: not well-formed XML") from None
    boxes, classes, difficult = [], [], []
    lookup = {name: i for i, name in enumerate(DETECTION_CLASSES)}
    for number, obj in enumerate(root.iter("object"), 1):
        where = f"object {number}"
        name = _xml_text(path, obj, "name", where).lower()
        if name not in lookup:
            raise FormatError(path, f"{where}: unknown class {name!r}, expected one of {', '.join(DETECTION_CLASSES)}")
        bndbox = obj.find("bndbox")
        if bndbox is None:
            raise FormatError(path, f"{where}: <bndbox> missing")
        box = [
            _parse_number(path, _xml_text(path, bndbox, tag, where), f"{where}, {tag}")
            for tag in ("xmin", "ymin", "xmax", "ymax")
        ]
        if not np.isfinite(box).all() or box[2] <= box[0] or box[3] <= box[1]:
            raise FormatError(path, f"{where}: bndbox {box} is not a box with xmax > xmin and ymax > ymin")
        flag = obj.find("difficult")
        difficult.append(flag is not None and (flag.text or "0").strip() not in ("0", "", "false"))
        boxes.append(box)
        classes.append(lookup[name])
    if not boxes:
        return Boxes.empty()
    return Boxes(np.array(boxes), np.array(classes), np.array(difficult))


def write_voc_xml(path: str | Path, boxes: Boxes, image_size: tuple[int, int], filename: str) -> None:
    """Integer pixel corners, as VOC tools expect."""
    root = ET.Element("annotation")
    ET.SubElement(root, "folder").text = "image"
    ET.SubElement(root, "filename").text = filename
    size = ET.SubElement(root, "size")
    for tag, value in zip(("width", "height", "depth"), (*image_size, 3)):
        ET.SubElement(size, tag).text = str(value)
    for box, cls, hard in zip(boxes.xyxy.tolist(), boxes.classes.tolist(), boxes.difficult.tolist()):
        obj = ET.SubElement(root, "object")
        ET.SubElement(obj, "name").text = DETECTION_CLASSES[cls]
        ET.SubElement(obj, "pose").text = "Unspecified"
        ET.SubElement(obj, "truncated").text = "0"
        ET.SubElement(obj, "difficult").text = str(int(hard))
        bndbox = ET.SubElement(obj, "bndbox")
        for tag, value in zip(("xmin", "ymin", "xmax", "ymax"), box):
            ET.SubElement(bndbox, tag).text = str(int(round(value)))
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


# --- class lists ------------------------------------------------------------------------------


def normalise_class_name(name: str) -> str:
    """'_background_', 'Background ' and 'background' are one class."""
    return re.sub(r"\s+", "_", name.strip().strip("'\"").strip("_").lower())


def read_label_mapping(path: str | Path) -> tuple[str, ...]:
    """Semantic class names by mask value, parsed tolerantly (the real file's format is unseen).

    Accepts a name a line ("background"), index and name in either order with any of space, tab,
    ``:``, ``,``, ``=`` between them ("0 background", "0: background", "background,0"), a header
    line, a colour per class ("background 0 0 0"), "255 ignore" entries, and a Python/JSON dict or
    list. A missing or empty file gives ``SEMANTIC_CLASSES``.
    """
    path = Path(path)
    if not path.is_file():
        return SEMANTIC_CLASSES
    text = _read_text(path).strip()
    if not text:
        return SEMANTIC_CLASSES
    pairs = _mapping_literal(path, text) if text[0] in "{[" else _mapping_lines(path, text)
    pairs = [(index, name) for index, name in pairs if 0 <= index != IGNORED_MAPPING_INDEX]
    by_index: dict[int, str] = {}
    for index, name in pairs:
        if index in by_index:
            raise FormatError(path, f"index {index} given twice ({by_index[index]!r} and {name!r})")
        by_index[index] = normalise_class_name(name)
    missing = sorted(set(range(len(by_index))) - set(by_index))
    if missing:
        raise FormatError(path, f"class indices must run 0..{len(by_index) - 1}: index {missing[0]} is missing")
    return tuple(by_index[i] for i in range(len(by_index)))


def _mapping_literal(path: Path, text: str) -> list[tuple[int, str]]:
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as error:
        raise FormatError(path, f"starts like a dict/list but does not parse: {error}") from None
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return list(enumerate(value))
    if isinstance(value, dict):
        pairs = []
        for key, item in value.items():
            index, name = (key, item) if isinstance(key, int) else (item, key)
            if not isinstance(index, int) or not isinstance(name, str):
                raise FormatError(path, f"entry {key!r}: {item!r} is not an index and a name")
            pairs.append((index, name))
        return pairs
    raise FormatError(path, "a literal label mapping must be a list of names or a dict of index and name")


def _mapping_lines(path: Path, text: str) -> list[tuple[int, str]]:
    parsed = []  # (line number, integers, name tokens)
    for line_no, line in enumerate(text.splitlines(), 1):
        tokens = [t.strip("'\"") for t in re.split(r"[\s,:;=]+", line.strip()) if t.strip("'\"")]
        if not tokens or tokens[0].startswith("#"):
            continue
        numbers = [int(t) for t in tokens if re.fullmatch(r"-?\d+", t)]
        names = [t for t in tokens if not re.fullmatch(r"-?\d+", t)]
        parsed.append((line_no, numbers, names))
    if len(parsed) > 1 and not parsed[0][1] and all(len(numbers) == 1 for _, numbers, _ in parsed[1:]):
        parsed = parsed[1:]  # a header such as "index,name"
    pairs = []
    for position, (line_no, numbers, names) in enumerate(parsed):
        if not names:
            raise FormatError(path, f"line {line_no}: no class name")
        if len(numbers) not in (0, 1, 3, 4):
            raise FormatError(path, f"line {line_no}: expected a name with an index and/or an R G B colour")
        explicit_index = len(numbers) in (1, 4)
        if explicit_index != (len(parsed[0][1]) in (1, 4)):
            raise FormatError(path, f"line {line_no}: some lines give an index and some do not")
        pairs.append((numbers[0] if explicit_index else position, "_".join(names)))
    return pairs


def read_class_names(path: str | Path) -> tuple[str, ...]:
    """labelme2voc's class_names.txt: one name a line, `_background_` first."""
    return tuple(normalise_class_name(line) for line in _read_text(Path(path)).splitlines() if line.strip())


# --- images and masks -------------------------------------------------------------------------


def image_size_of(path: str | Path) -> tuple[int, int]:
    """(width, height) from the JPEG or PNG header, without decoding pixels."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            head = f.read(26)
            if head.startswith(PNG_SIGNATURE):
                if len(head) < 24 or head[12:16] != b"IHDR":
                    raise FormatError(path, "PNG without an IHDR chunk (truncated?)")
                return struct.unpack(">II", head[16:24])
            if head.startswith(JPEG_SOI):
                f.seek(2)
                return _jpeg_size(path, f)
    except FileNotFoundError:
        raise FormatError(path, "file missing") from None
    except OSError as error:
        raise FormatError(path, f"cannot read: {error.strerror or error}") from None
    raise FormatError(path, f"not a JPEG or PNG image (starts with bytes {head[:8].hex(' ')})")


def _jpeg_size(path: Path, f) -> tuple[int, int]:
    while True:
        offset = f.tell()
        marker = f.read(2)
        while len(marker) == 2 and marker[0] == 0xFF and marker[1] == 0xFF:
            marker = marker[1:] + f.read(1)  # fill bytes
        if len(marker) < 2 or marker[0] != 0xFF:
            raise FormatError(path, f"byte offset {offset}: no JPEG marker where one should be (corrupted, truncated?)")
        if 0xD0 <= marker[1] <= 0xD7 or marker[1] == 0x01:
            continue
        length_bytes = f.read(2)
        if len(length_bytes) < 2:
            raise FormatError(path, f"byte offset {offset}: truncated JPEG segment")
        (length,) = struct.unpack(">H", length_bytes)
        if marker[1] in JPEG_SOF_MARKERS:
            frame = f.read(5)
            if len(frame) < 5:
                raise FormatError(path, f"byte offset {offset}: truncated JPEG frame header")
            height, width = struct.unpack(">HH", frame[1:5])
            return width, height
        if marker[1] in (0xD9, 0xDA):
            raise FormatError(path, f"byte offset {offset}: image data before any frame header (SOF)")
        f.seek(offset + 2 + length)


def _check_complete(path: Path, data: bytes) -> None:
    """A truncated JPEG still decodes (grey bottom rows): require the end marker."""
    if data.startswith(JPEG_SOI) and not data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
        raise FormatError(path, f"JPEG has no end marker after {len(data)} bytes (truncated file?)")
    if data.startswith(PNG_SIGNATURE) and b"IEND" not in data[-32:]:
        raise FormatError(path, f"PNG has no IEND chunk after {len(data)} bytes (truncated file?)")


def _decode(path: Path, data: bytes, flags: int) -> np.ndarray:
    if not data.startswith((JPEG_SOI, PNG_SIGNATURE)):
        raise FormatError(path, f"not a JPEG or PNG image (starts with bytes {data[:8].hex(' ')})")
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise FormatError(path, "OpenCV cannot decode this image (corrupted?)")
    return image


def read_image(path: str | Path) -> np.ndarray:
    """H x W x 3 uint8 BGR."""
    path = Path(path)
    return _decode(path, _read_bytes(path), cv2.IMREAD_COLOR)


def verify_image(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image proven decodable: header, end marker, and a 1/8-scale decode
    (which runs the whole entropy stream at a fraction of the cost of a full decode)."""
    path = Path(path)
    data = _read_bytes(path)
    _decode(path, data, cv2.IMREAD_REDUCED_GRAYSCALE_8)
    return image_size_of(path)


def _png_chunks(data: bytes) -> Iterable[tuple[bytes, bytes]]:
    offset = len(PNG_SIGNATURE)
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset : offset + 8])
        yield kind, data[offset + 8 : offset + 8 + length]
        offset += 12 + length


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _identity_palette(data: bytes) -> bytes:
    """The same PNG with palette entry i set to grey i and transparency dropped, so OpenCV (which
    expands palettes to colour) decodes the palette indices themselves."""
    out = [PNG_SIGNATURE]
    for kind, payload in _png_chunks(data):
        if kind == b"tRNS":
            continue
        if kind == b"PLTE":
            payload = bytes(i for i in range(len(payload) // 3) for _ in range(3))
        out.append(_png_chunk(kind, payload))
    return b"".join(out)


def read_mask(path: str | Path) -> np.ndarray:
    """Single-channel uint8 values; a palette PNG gives its palette indices, not its colours."""
    path = Path(path)
    data = _read_bytes(path)
    palette = data.startswith(PNG_SIGNATURE) and len(data) > 25 and data[25] == 3
    mask = _decode(path, _identity_palette(data) if palette else data, cv2.IMREAD_UNCHANGED)
    if mask.ndim == 3:
        colour = mask[:, :, :3]
        if not palette and not ((colour == colour[:, :, :1]).all()):
            raise FormatError(path, "colour image: expected single-channel class indices (greyscale or palette PNG)")
        mask = colour[:, :, 0]
    if mask.dtype != np.uint8:
        if mask.max(initial=0) > 255:
            raise FormatError(path, f"{mask.dtype} mask with values up to {mask.max()}: expected 0..255")
        mask = mask.astype(np.uint8)
    return np.ascontiguousarray(mask)


def voc_colormap(count: int = 256) -> np.ndarray:
    """The PASCAL VOC / labelme palette: (count, 3) uint8 RGB."""
    index = np.arange(count)
    colours = np.zeros((count, 3), np.uint8)
    for bit in range(8):
        for channel in range(3):
            colours[:, channel] |= (((index >> (3 * bit + channel)) & 1) << (7 - bit)).astype(np.uint8)
    return colours


def write_palette_png(path: str | Path, indices: np.ndarray, palette: np.ndarray | None = None) -> None:
    """An 8-bit palette PNG as labelme2voc writes it (OpenCV cannot write palettes)."""
    indices = np.ascontiguousarray(indices, np.uint8)
    height, width = indices.shape
    palette = voc_colormap() if palette is None else palette
    rows = np.concatenate([np.zeros((height, 1), np.uint8), indices], axis=1)  # filter byte 0 per row
    png = b"".join([
        PNG_SIGNATURE,
        _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 3, 0, 0, 0)),
        _png_chunk(b"PLTE", np.asarray(palette, np.uint8).tobytes()),
        _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)),
        _png_chunk(b"IEND", b""),
    ])
    Path(path).write_bytes(png)


# --- splits and conditions --------------------------------------------------------------------


def frame_id_of(token: str) -> str:
    """The frame id named by a split token: bare id or path. Only a file suffix is stripped, so a
    timestamp id such as ``1664246698.44130`` stays whole (``Path.stem`` would cut it)."""
    name = Path(token.strip()).name
    stem, suffix = name[: name.rfind(".")], name[name.rfind(".") :]
    return stem if "." in name and suffix.lower() in FRAME_FILE_SUFFIXES else name


def read_split_lines(path: str | Path) -> list[tuple[int, str]]:
    """(line number, frame id) of each non-empty line: the id from the line's first token."""
    path = Path(path)
    return [
        (line_no, frame_id_of(line.split()[0]))
        for line_no, line in enumerate(_read_text(path).splitlines(), 1)
        if line.strip()
    ]


def read_split(path: str | Path) -> list[str]:
    return [frame_id for _, frame_id in read_split_lines(path)]


def read_information_list(
    path: str | Path, *, problems: list[FormatError] | None = None
) -> dict[str, dict[str, str]]:
    """Frame id -> the row's other columns (lower-case names, stripped values).

    The id column is ``id`` (or ``frame_id``/``name``/``image``; else the first column); pandas'
    unnamed index column is dropped.
    """
    path = Path(path)
    lines = _read_text(path).splitlines()
    reader = csv.reader(lines)
    header = [name.strip().lower() for name in next(reader, [])]
    if not header:
        error = FormatError(path, "empty file: expected a header such as `id,time,lighting,weather,waterway`")
        if problems is None:
            raise error
        problems.append(error)
        return {}
    id_column = next((header.index(c) for c in ("id", "frame_id", "name", "image") if c in header), 0)
    rows: dict[str, dict[str, str]] = {}
    first_line: dict[str, int] = {}
    for fields in reader:
        line_no = reader.line_num
        if not any(f.strip() for f in fields):
            continue
        try:
            if len(fields) != len(header):
                raise FormatError(path, f"line {line_no}: {len(fields)} fields but the header names {len(header)}")
            frame_id = frame_id_of(fields[id_column])
            if frame_id in rows:
                earlier = first_line[frame_id]
                raise FormatError(path, f"line {line_no}: frame {frame_id!r} already listed on line {earlier}")
        except FormatError as error:
            if problems is None:
                raise
            problems.append(error)
            continue
        rows[frame_id] = {
            k: v.strip() for i, (k, v) in enumerate(zip(header, fields)) if i != id_column and not _is_unnamed(k)
        }
        first_line[frame_id] = line_no
    return rows


def write_information_list(path: str | Path, rows: dict[str, dict[str, str]], columns: list[str]) -> None:
    with Path(path).open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(["id", *columns])
        for frame_id, row in rows.items():
            writer.writerow([frame_id, *(row.get(c, "") for c in columns)])
