"""The runtime's messages as Foxglove schemas on the channels of one ``foxglove.Context``: the same
view goes to a WebSocket server (live) or to an MCAP file (the recorder), so Foxglove and
Lichtblick show a recording exactly as they show the vessel live.

Frames (``/tf``): ``vessel`` (x forward, y left, z up, for an upright 3D view) holds ``body``
(the runtime's body frame: x forward, y right, z down, origin on the water below the camera),
which holds ``camera`` (optical: x right, y down, z forward, at the mounting's height and
pitch), which holds ``radar`` (the WaterScenes radar frame, placed by the calibration).
Boxes go on the camera image as ``ImageAnnotations``, obstacles into the body frame as a
``SceneUpdate``, the drivable grid as a ``Grid`` (fields ``state`` = 0 unknown / 1 free /
2 occupied and ``red green blue alpha`` for the colour map), the vessel and every georeferenced
obstacle as ``LocationFix``, status as JSON and each change of its degraded reasons as a ``Log``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import (
    CompressedImageChannel,
    FrameTransformsChannel,
    GridChannel,
    ImageAnnotationsChannel,
    LocationFixChannel,
    LogChannel,
    PointCloudChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    CompressedImage,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    Grid,
    ImageAnnotations,
    LocationFix,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point2,
    PointCloud,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextAnnotation,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, StatusMsg
from edge_runtime.perception.geometry import CameraGeometry
from edge_runtime.waterscenes.schema import RadarPoints

NEAR_M = 20.0  # boxes nearer than this are drawn red, the rest amber (as the preview draws them)
RED, AMBER, WHITE = Color(r=1, g=0.1, b=0.1, a=1), Color(r=1, g=0.78, b=0, a=1), Color(r=1, g=1, b=1, a=1)
# rgba per cell state: unknown grey, free water blue, occupied red
CELL_RGBA = np.array([[128, 128, 128, 90], [0, 150, 255, 110], [255, 40, 40, 220]], np.uint8)
OBSTACLE_SIZE_M = 2.0
SUMMARY_S = 10.0  # the health and every reason go to /log this often, besides each change
# level frame (x right, y down, z forward) -> body (x forward, y right, z down)
LEVEL_TO_BODY = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# Grid cells: its local x runs along our columns (body y), local y along our rows (body x), so
# the grid's pose turns (x, y, z) into (y, x, -z): 180 degrees about (1, 1, 0) / sqrt(2)
GRID_ROTATION = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)
TOPICS = {
    "image": "/camera/image", "annotations": "/camera/annotations", "obstacles": "/obstacles",
    "grid": "/drivable_grid", "radar": "/radar/points", "tf": "/tf", "vessel_fix": "/vessel/fix",
    "obstacle_fix": "/obstacles/fix", "status": "/status", "log": "/log",
}


@dataclass(frozen=True)
class Mounting:
    """Where the camera is, from the runtime's ``[camera]`` section (as the ``info`` reply has it)."""

    width: int
    height: int
    hfov_deg: float
    height_m: float
    pitch_deg: float

    @classmethod
    def from_camera_section(cls, camera: dict[str, Any]) -> "Mounting":
        return cls(int(camera["width"]), int(camera["height"]), float(camera["hfov_deg"]), float(camera["height_m"]),
                   float(camera["pitch_deg"]))

    def geometry(self) -> CameraGeometry:
        return CameraGeometry.from_mounting((self.width, self.height), self.hfov_deg, self.height_m, self.pitch_deg)


def stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def quaternion(rotation: np.ndarray) -> Quaternion:
    """A 3x3 rotation matrix as a unit quaternion (Shepperd's method, stable near 180 degrees)."""
    m = np.asarray(rotation, np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x, y, z = s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0]
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        w = (m[k, j] - m[j, k]) / s
        x, y, z = q
    return Quaternion(x=x, y=y, z=z, w=w)


def transforms(mounting: Mounting, ns: int) -> FrameTransforms:
    """vessel -> body -> camera -> radar, as the mounting places them."""
    geometry = mounting.geometry()
    body_camera = LEVEL_TO_BODY @ geometry.R_camera_level.T
    T = geometry.T_camera_radar
    t = stamp(ns)
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=t, parent_frame_id="vessel", child_frame_id="body", translation=Vector3(),
                       rotation=Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)),
        FrameTransform(timestamp=t, parent_frame_id="body", child_frame_id="camera",
                       translation=Vector3(x=0.0, y=0.0, z=-mounting.height_m), rotation=quaternion(body_camera)),
        FrameTransform(timestamp=t, parent_frame_id="camera", child_frame_id="radar",
                       translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                       rotation=quaternion(T[:3, :3])),
    ])


def label(det: Any) -> str:
    """``boat 0.87 23 m radar``: class, score, range and where the range came from."""
    where = f"{det.range_m:.0f} m {det.range_source}" if det.range_m is not None else "no range"
    return f"{det.class_name} {det.score:.2f} {where}"


def image_annotations(msg: DetectionsMsg, scale: float) -> ImageAnnotations:
    """Every box as a closed outline and its label, in the pixels of an image ``scale`` times the camera's."""
    t = stamp(msg.stamp.wall_ns)
    outlines, texts = [], []
    for det in msg.detections:
        x1, y1, x2, y2 = (v * scale for v in det.box_xyxy)
        colour = RED if det.range_m is not None and det.range_m < NEAR_M else AMBER
        outlines.append(PointsAnnotation(
            timestamp=t, type=PointsAnnotationType.LineLoop, outline_color=colour, thickness=2.0,
            points=[Point2(x=x1, y=y1), Point2(x=x2, y=y1), Point2(x=x2, y=y2), Point2(x=x1, y=y2)]))
        texts.append(TextAnnotation(timestamp=t, position=Point2(x=x1, y=max(12.0, y1 - 4)), text=label(det),
                                    font_size=13.0, text_color=colour, background_color=Color(r=0, g=0, b=0, a=0.6)))
    return ImageAnnotations(points=outlines, texts=texts)


def scene_update(msg: DetectionsMsg) -> SceneUpdate:
    """The obstacles with a body position as cubes with their label; the previous set is removed."""
    t = stamp(msg.stamp.wall_ns)
    entities = []
    for i, det in enumerate(msg.detections):
        if det.position_body_m is None:
            continue
        x, y = det.position_body_m
        colour = RED if det.range_m is not None and det.range_m < NEAR_M else AMBER
        half = OBSTACLE_SIZE_M / 2
        entities.append(SceneEntity(
            timestamp=t, frame_id="body", id=f"obstacle-{i}",
            cubes=[CubePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=-half), orientation=Quaternion(w=1.0)),
                                 size=Vector3(x=OBSTACLE_SIZE_M, y=OBSTACLE_SIZE_M, z=OBSTACLE_SIZE_M), color=colour)],
            texts=[TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=-OBSTACLE_SIZE_M - 1.0),
                                           orientation=Quaternion(w=1.0)),
                                 billboard=True, font_size=14.0, scale_invariant=True, color=WHITE, text=label(det))],
        ))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=t, type=SceneEntityDeletionType.All)],
                       entities=entities)


def grid_message(msg: GridMsg) -> Grid:
    """The drivable grid in the body frame: ``state`` and an rgba colour per cell."""
    cells = msg.to_array()
    data = np.concatenate([cells[..., None], CELL_RGBA[cells]], axis=-1)  # rows x cols x 5
    u8 = PackedElementFieldNumericType.Uint8
    fields = [PackedElementField(name=name, offset=i, type=u8)
              for i, name in enumerate(("state", "red", "green", "blue", "alpha"))]
    return Grid(timestamp=stamp(msg.stamp.wall_ns), frame_id="body",
                pose=Pose(position=Vector3(x=msg.x_min, y=msg.y_min, z=0.0), orientation=GRID_ROTATION),
                column_count=msg.cols, cell_size=Vector2(x=msg.cell_m, y=msg.cell_m), row_stride=msg.cols * 5,
                cell_stride=5, fields=fields, data=np.ascontiguousarray(data).tobytes())


def point_cloud(points: RadarPoints, wall_ns: int) -> PointCloud:
    """Every radar return with every WaterScenes column (float64), in the radar frame: lossless, so
    a replay reads back the point set perception had."""
    f64 = PackedElementFieldNumericType.Float64
    fields = [PackedElementField(name=name, offset=8 * i, type=f64) for i, name in enumerate(points.columns)]
    return PointCloud(timestamp=stamp(wall_ns), frame_id="radar", pose=Pose(orientation=Quaternion(w=1.0)),
                      point_stride=8 * len(points.columns), fields=fields,
                      data=np.ascontiguousarray(points.data, "<f8").tobytes())


def location_fixes(msg: DetectionsMsg) -> tuple[LocationFix | None, list[LocationFix]]:
    """The vessel's fix (None without a pose with a position) and one per georeferenced obstacle."""
    t = stamp(msg.stamp.wall_ns)
    pose = msg.vessel_pose
    vessel = None
    if pose is not None and pose.lat_deg is not None and pose.lon_deg is not None:
        vessel = LocationFix(timestamp=t, frame_id="vessel", latitude=pose.lat_deg, longitude=pose.lon_deg,
                             altitude=pose.alt_m or 0.0, heading=pose.heading_deg)
    obstacles = [LocationFix(timestamp=t, frame_id=det.class_name, latitude=det.lat, longitude=det.lon,
                             color=RED if det.range_m is not None and det.range_m < NEAR_M else AMBER)
                 for det in msg.detections if det.lat is not None and det.lon is not None]
    return vessel, obstacles


class FoxgloveView:
    """The channels of one context, and the conversions that fill them."""

    def __init__(self, context: foxglove.Context, mounting: Mounting | None, radar: bool = False) -> None:
        """``radar``: a ``/radar/points`` channel (the recorder's, which reads the radar ring; zenoh
        carries no radar points, so the live view has none)."""
        self.mounting = mounting
        self.image = CompressedImageChannel(TOPICS["image"], context=context)
        self.annotations = ImageAnnotationsChannel(TOPICS["annotations"], context=context)
        self.obstacles = SceneUpdateChannel(TOPICS["obstacles"], context=context)
        self.grid = GridChannel(TOPICS["grid"], context=context)
        self.radar = PointCloudChannel(TOPICS["radar"], context=context) if radar else None
        self.tf = FrameTransformsChannel(TOPICS["tf"], context=context)
        self.vessel_fix = LocationFixChannel(TOPICS["vessel_fix"], context=context)
        self.obstacle_fix = LocationFixChannel(TOPICS["obstacle_fix"], context=context)
        self.status = foxglove.Channel(TOPICS["status"], message_encoding="json", context=context)
        self.log = LogChannel(TOPICS["log"], context=context)
        self.image_width: int | None = None  # of the images on /camera/image, for the annotations' scale
        self.reasons: set[str] = set()
        self.health = ""
        self.summary_ns = 0

    def camera_image(self, jpeg: bytes, wall_ns: int, width: int) -> None:
        self.image_width = width
        self.image.log(CompressedImage(timestamp=stamp(wall_ns), frame_id="camera", data=jpeg, format="jpeg"),
                       log_time=wall_ns)

    def detections(self, msg: DetectionsMsg) -> None:
        ns = msg.stamp.wall_ns
        if self.mounting is not None:
            self.tf.log(transforms(self.mounting, ns), log_time=ns)
            scale = (self.image_width or self.mounting.width) / self.mounting.width
            self.annotations.log(image_annotations(msg, scale), log_time=ns)
        self.obstacles.log(scene_update(msg), log_time=ns)
        vessel, obstacles = location_fixes(msg)
        if vessel is not None:
            self.vessel_fix.log(vessel, log_time=ns)
        for fix in obstacles:
            self.obstacle_fix.log(fix, log_time=ns)

    def drivable_grid(self, msg: GridMsg) -> None:
        self.grid.log(grid_message(msg), log_time=msg.stamp.wall_ns)

    def radar_points(self, points: RadarPoints, wall_ns: int) -> None:
        self.radar.log(point_cloud(points, wall_ns), log_time=wall_ns)

    def status_message(self, msg: StatusMsg, payload: bytes) -> None:
        """Status as JSON; a Log line for each reason that appears or clears, and the health with every
        reason when it changes and every ``SUMMARY_S`` (for a client that connects later)."""
        ns = msg.stamp.wall_ns
        self.status.log(payload, log_time=ns)
        reasons = set(msg.degraded)
        lines = [(LogLevel.Warning, f"degraded: {r}") for r in sorted(reasons - self.reasons)]
        lines += [(LogLevel.Info, f"cleared: {r}") for r in sorted(self.reasons - reasons)]
        if msg.health != self.health or ns - self.summary_ns >= SUMMARY_S * 1e9:
            self.summary_ns = ns
            level = {"ok": LogLevel.Info, "degraded": LogLevel.Warning}.get(msg.health, LogLevel.Error)
            lines.append((level, f"health {msg.health}" + (": " + "; ".join(msg.degraded) if msg.degraded else "")))
        for level, text in lines:
            self.log.log(Log(timestamp=stamp(ns), level=level, message=text, name=f"usv-edge/{msg.vessel}"),
                         log_time=ns)
        self.reasons, self.health = reasons, msg.health
