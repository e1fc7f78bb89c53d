"""The in-memory records of one WaterScenes frame, shared by the reader, the writer, the synthetic
world, training and the runtime's replay driver.

Conventions (docs/reference.md, "WaterScenes on disk"):
- Camera and radar frames: X lateral (right), Y down, Z forward, metres.
- Images are H x W x 3 uint8 in OpenCV's BGR order.
- Boxes are pixel x1, y1, x2, y2 in the frame's own image.
- Semantic masks hold class indices in the order of ``SEMANTIC_CLASSES``; 255 means ignore.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DETECTION_CLASSES: tuple[str, ...] = ("pier", "buoy", "sailor", "ship", "boat", "vessel", "kayak")

# Semantic order of the public release, backed by pixel histograms of the masks (water the most
# frequent, kayak the rarest; not the detection order); `semantic/label_mapping.txt` overrides it
# when present. Water is the drivable area.
SEMANTIC_CLASSES: tuple[str, ...] = (
    "background", "ship", "buoy", "sailor", "pier", "boat", "vessel", "kayak", "water",
)
WATER_CLASS = "water"
SEMANTIC_IGNORE = 255

# The documented column order of a radar CSV. Extra columns (host_speed, host_yaw, ...) follow.
RADAR_COLUMNS: tuple[str, ...] = (
    "timestamp", "range", "doppler", "azimuth", "elevation", "power",
    "x", "y", "z", "comp_height", "comp_velocity", "u", "v", "label", "instance",
)

# Conditions of information_list.csv that the paper's adverse-condition table uses.
TIME_OF_DAY = ("daytime", "nightfall", "night")
LIGHTING = ("normal", "dim", "strong")
WEATHER = ("sunny", "overcast", "rainy", "snowy")
WATERWAY = ("river", "lake", "canal", "moat")

IMAGE_SIZE = (1920, 1080)  # (width, height) of the real dataset's camera


def radar_spherical(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range (m), azimuth and elevation (degrees) of radar-frame points (N, 3), as the CSV columns hold
    them: range = |xyz|, azimuth = atan2(X, Z) (positive right), elevation = atan2(-Y, hypot(X, Z))
    (positive up). One definition for live radars and the synthetic one, so they cannot disagree."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return np.linalg.norm(xyz, axis=1), np.degrees(np.arctan2(x, z)), np.degrees(np.arctan2(-y, np.hypot(x, z)))


@dataclass
class RadarPoints:
    """Radar returns as one float64 array, one row per point.

    The first columns are always ``RADAR_COLUMNS`` in that order (a column missing from the file
    is NaN); any extra columns of the file follow, named in ``columns``. float64 because frame
    timestamps are Unix seconds.
    """

    data: np.ndarray
    columns: tuple[str, ...] = RADAR_COLUMNS

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.shape[1] != len(self.columns):
            raise ValueError(
                f"radar data has shape {self.data.shape}, expected (N, {len(self.columns)}) "
                f"for columns {self.columns}"
            )
        if self.columns[: len(RADAR_COLUMNS)] != RADAR_COLUMNS:
            raise ValueError(f"radar columns must start with {RADAR_COLUMNS}, got {self.columns}")

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    @classmethod
    def empty(cls, extra_columns: tuple[str, ...] = ()) -> "RadarPoints":
        columns = RADAR_COLUMNS + tuple(extra_columns)
        return cls(np.zeros((0, len(columns)), np.float64), columns)

    @classmethod
    def from_columns(cls, **values: np.ndarray) -> "RadarPoints":
        """Build from named 1-D arrays; documented columns not given are NaN."""
        n = len(next(iter(values.values()))) if values else 0
        extra = tuple(k for k in values if k not in RADAR_COLUMNS)
        columns = RADAR_COLUMNS + extra
        data = np.full((n, len(columns)), np.nan, np.float64)
        for i, name in enumerate(columns):
            if name in values:
                data[:, i] = values[name]
        return cls(data, columns)

    def select(self, mask: np.ndarray) -> "RadarPoints":
        return RadarPoints(self.data[mask], self.columns)

    @staticmethod
    def concat(parts: "list[RadarPoints]") -> "RadarPoints":
        """Stack frames (for accumulation); extra columns kept only where every part has them."""
        if not parts:
            return RadarPoints.empty()
        common = [c for c in parts[0].columns if all(c in p.columns for p in parts)]
        data = np.concatenate([p.data[:, [p.columns.index(c) for c in common]] for p in parts])
        return RadarPoints(data, tuple(common))


@dataclass
class Calibration:
    """``T_camera_radar`` (4x4) and the camera projection ``P`` (3x4): uvw = P @ T @ [x y z 1]."""

    T_camera_radar: np.ndarray
    P: np.ndarray

    def __post_init__(self) -> None:
        self.T_camera_radar = np.asarray(self.T_camera_radar, np.float64).reshape(4, 4)
        self.P = np.asarray(self.P, np.float64).reshape(3, 4)

    @property
    def radar_to_image(self) -> np.ndarray:
        """The 3x4 matrix P @ T that maps homogeneous radar points to homogeneous pixels."""
        return self.P @ self.T_camera_radar


@dataclass
class Boxes:
    """Labelled boxes of one frame, in pixels of that frame's image."""

    xyxy: np.ndarray  # (N, 4) float32
    classes: np.ndarray  # (N,) int64 indices into DETECTION_CLASSES
    difficult: np.ndarray | None = None  # (N,) bool

    def __post_init__(self) -> None:
        self.xyxy = np.asarray(self.xyxy, np.float32).reshape(-1, 4)
        self.classes = np.asarray(self.classes, np.int64).reshape(-1)
        if self.difficult is None:
            self.difficult = np.zeros(len(self.classes), bool)
        self.difficult = np.asarray(self.difficult, bool).reshape(-1)
        if not (len(self.xyxy) == len(self.classes) == len(self.difficult)):
            raise ValueError("boxes, classes and difficult flags differ in length")

    def __len__(self) -> int:
        return len(self.classes)

    @classmethod
    def empty(cls) -> "Boxes":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int64))


@dataclass
class Sample:
    """One frame, loaded: what the reader returns, the writer takes and the synthetic world makes.

    A mask that is None is "not labelled" (ignored in the loss), never "all background".
    ``radar_accumulated`` maps a frame count (3, 5) to the accumulated point cloud.
    """

    frame_id: str
    image: np.ndarray
    radar: RadarPoints
    calib: Calibration
    boxes: Boxes
    timestamp: float = 0.0
    semantic: np.ndarray | None = None
    free_space: np.ndarray | None = None
    waterline: np.ndarray | None = None
    radar_accumulated: dict[int, RadarPoints] = field(default_factory=dict)
    conditions: dict[str, str] = field(default_factory=dict)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.image.shape[1]), int(self.image.shape[0])
