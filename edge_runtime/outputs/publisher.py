"""The zenoh publisher process: everything the runtime tells the world goes out from here
(topics.py lists the keys; docs/interfaces.md documents them).

- ``detections`` and ``drivable_grid``: the two parts of each ``perception`` ring record, as soon
  as the record appears: the grid as it is, the detections with the vessel's pose and each
  detection's latitude and longitude added (``interfaces.pose.georeference_detections``, from the
  MAVLink bridge's ``vessel`` ring; ``vessel_pose`` null while no fresh pose is there);
- ``preview``: at ``[outputs] preview_hz``, the camera frame the newest detections came from
  (the newest frame when that one has left the ring), boxes and ranges drawn, JPEG;
- ``status``: at ``[outputs] status_hz``, every component's health record (``read_health``) folded
  into one ``StatusMsg``;
- ``alive``: a liveliness token, held while this process runs;
- ``info``: a queryable answering with the running configuration and the model's metadata.
"""

from __future__ import annotations

import logging
import math
import time

import cv2
import numpy as np
import zenoh

from edge_runtime import __version__
from edge_runtime import topics
from edge_runtime.config import RuntimeConfig, as_dict
from edge_runtime.interfaces.health import HealthRecord
from edge_runtime.interfaces.records import RecordError, decode_camera
from edge_runtime.interfaces.messages import (
    ComponentStatus,
    DetectionsMsg,
    InfoMsg,
    MessageError,
    StatusMsg,
    TimeStamp,
    decode_detections,
    encode_info,
    encode_status,
    frame_gaps,
    plain,
    split_perception,
)
from edge_runtime.interfaces.pose import PoseRecord, VesselPoseReader, georeference_detections
from edge_runtime.model_metadata import ModelMetadata
from edge_runtime.outputs.zenoh_session import open_session
from edge_runtime.precision import choose_precision
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import HealthReporter, process_table, read_health, with_process_table
from edge_runtime.runtime.lifecycle import stop_requested
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.runtime.processes import ProcessSpec, enabled_processes
from edge_runtime.runtime.shm import DropCounter, LatestRing
from edge_runtime.runtime.supervisor import SUPERVISOR

log = logging.getLogger(__name__)
per_record_log = RateLimitedLog(log)

POLL_S = 0.02
PERCEPTION_STALE_S = 2.0  # no perception record for this long: status says so
DOWN_CHECK_S = 0.1  # how often the supervisor's list of down processes is looked at between status messages
JPEG_QUALITY = 80
SOURCE_LETTER = {"radar": "r", "water_plane": "w", "none": "?"}


# --------------------------------------------------------------------------- detections and grid


def perception_messages(payload: bytes | memoryview, pose: PoseRecord | None,
                        now_ns: int) -> tuple[DetectionsMsg, dict[str, bytes]]:
    """One ``perception`` ring record as what the publisher puts on zenoh, by topic suffix: the
    detections with the pose placed (``now_ns`` on our monotonic clock decides whether ``pose`` is
    still fresh) and the grid part unchanged; and the decoded detections (preview, status).
    A record that cannot be split or decoded raises ``MessageError`` and publishes nothing."""
    detections_part, grid_part = split_perception(payload)
    detections = decode_detections(detections_part)
    return detections, {"detections": georeference_detections(detections_part, pose, now_ns),
                        "drivable_grid": grid_part}


# --------------------------------------------------------------------------- status


def component_status(record: HealthRecord | None) -> ComponentStatus:
    """One health record (``read_health``) as a ``ComponentStatus``; None = never reported."""
    if record is None:
        return ComponentStatus("starting", "no health record yet", None, None)
    return ComponentStatus(
        state=record.state, reason=record.reason, pid=record.pid, alive_age_s=record.age_s,
        rates_hz=dict(record.rates_hz), latency_ms={stage: dict(values) for stage, values in record.latency_ms.items()},
        counters=dict(record.counters), cpu_percent=record.cpu_percent, rss_mb=record.rss_mb,
    )


def build_status(seq: int, vessel: str, records: dict[str, HealthRecord | None], specs: list[ProcessSpec],
                 latest: DetectionsMsg | None, perception_age_s: float | None) -> StatusMsg:
    """Fold the components' health into one verdict: "failed" when a critical component failed,
    "degraded" when anything else is not right (a component down or still starting, a lost
    sensor, no recent perception output), else "ok"."""
    critical = {spec.name for spec in specs if spec.critical}
    components = {name: component_status(record) for name, record in records.items()}
    failed_critical = [n for n, c in components.items() if c.state == "failed" and n in critical]
    reasons = [f"{n}: {c.state}" + (f" ({c.reason})" if c.reason else "")
               for n, c in components.items() if c.state != "ok"]
    if latest is not None and perception_age_s is not None and perception_age_s <= PERCEPTION_STALE_S:
        reasons = list(latest.degraded) + reasons
    elif perception_age_s is None:
        reasons.append("perception: no output yet")
    else:
        reasons.append(f"perception: no output for {perception_age_s:.1f} s")
    health = "failed" if failed_critical else ("degraded" if reasons else "ok")
    skipped, lost = frame_gaps({n: c.counters for n, c in components.items()})
    perception = records.get("perception")
    model = perception.extra.get("model", {}) if perception is not None else {}
    return StatusMsg(seq, TimeStamp(time.monotonic_ns(), time.time_ns()), vessel, health, reasons, components,
                     skipped=skipped, lost=lost, model=dict(model))


# --------------------------------------------------------------------------- preview


def render_preview(image_bgr: np.ndarray, message: DetectionsMsg, width: int) -> bytes:
    """The frame scaled to ``width`` with every detection's box, class, score and range drawn."""
    height = max(1, round(image_bgr.shape[0] * width / image_bgr.shape[1]))
    scale = width / image_bgr.shape[1]
    canvas = cv2.resize(image_bgr, (width, height), interpolation=cv2.INTER_AREA)
    for det in message.detections:
        x1, y1, x2, y2 = (int(round(v * scale)) for v in det.box_xyxy)
        colour = (0, 0, 255) if det.range_m is not None and det.range_m < 20 else (0, 220, 255)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 2)
        where = f"{det.range_m:.0f}m{SOURCE_LETTER[det.range_source]}" if det.range_m is not None else "?m"
        cv2.putText(canvas, f"{det.class_name} {det.score:.2f} {where}", (x1, max(12, y1 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    if message.degraded:
        cv2.putText(canvas, "DEGRADED: " + ", ".join(message.degraded), (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, (0, 0, 255), 1, cv2.LINE_AA)
    ok, jpeg = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"JPEG encoding of a {width}x{height} preview failed")
    return jpeg.tobytes()


# --------------------------------------------------------------------------- info


def runtime_info(config: RuntimeConfig) -> InfoMsg:
    """The ``info`` reply; a model that cannot be read is reported, not fatal (perception says why)."""
    try:
        choice = choose_precision(config.perception.precision, config.model_path())
        model = {**plain(ModelMetadata.from_file(choice.path)), "chosen": choice.describe()}
    except Exception as error:  # MetadataError, FileNotFoundError: already the perception's failure
        model = {"error": str(error)}
    return InfoMsg(__version__, config.vessel.name, plain(as_dict(config)), model)


# --------------------------------------------------------------------------- the process


class _Outputs:
    """The declared publishers, token and queryable of one session."""

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.publishers = {
            t.suffix: session.declare_publisher(topics.key(prefix, t.suffix), encoding=zenoh.Encoding(t.encoding),
                                                congestion_control=zenoh.CongestionControl.DROP)
            for t in topics.TOPICS if t.kind == topics.PUT
        }
        self.token = session.liveliness().declare_token(topics.key(prefix, "alive"))
        self.info_key = topics.key(prefix, "info")
        self.queryable = session.declare_queryable(self.info_key)
        self.info_encoding = zenoh.Encoding(topics.TOPIC_BY_SUFFIX["info"].encoding)

    def put(self, suffix: str, payload: bytes) -> None:
        self.publishers[suffix].put(payload)

    def answer_queries(self, info: bytes) -> int:
        answered = 0
        while (query := self.queryable.try_recv()) is not None:
            with query:  # ends the query: the querier's get() returns now, not at its timeout
                query.reply(self.info_key, info, encoding=self.info_encoding)
            answered += 1
        return answered

    def close(self) -> None:
        self.queryable.undeclare()
        self.token.undeclare()
        for publisher in self.publishers.values():
            publisher.undeclare()


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """Process entry (runtime/processes.py): runs until ``stop_requested()``."""
    health = HealthReporter(instance, name)
    prefix = topics.check_prefix(config.zenoh.prefix)
    info = encode_info(runtime_info(config))
    specs = enabled_processes(config)
    try:
        with open_session(config.zenoh) as session:
            outputs = _Outputs(session, prefix)
            poses = VesselPoseReader(instance)  # the bridge may start later, or not at all
            log.info("publisher: serving %s/{%s} on %s", prefix, ",".join(t.suffix for t in topics.TOPICS),
                     ",".join(config.zenoh.listen) or "no listen endpoint")
            try:
                _loop(config, instance, health, outputs, poses, info, specs)
            finally:
                poses.close()
                outputs.close()
    except Exception as error:
        health.set_state("failed", f"{type(error).__name__}: {error}")
        raise
    finally:
        health.close()


def _loop(config: RuntimeConfig, instance: str, health: HealthReporter, outputs: _Outputs, poses: VesselPoseReader,
          info: bytes, specs: list[ProcessSpec]) -> None:
    perception_reader = streams.reader(streams.PERCEPTION, instance)
    camera_reader = streams.reader(streams.CAMERA, instance)
    drops = DropCounter()
    last_seq, latest, latest_ns = -1, None, None
    status_seq = 0
    status_period = 1.0 / config.outputs.status_hz
    preview_period = 1.0 / config.outputs.preview_hz if config.outputs.preview_hz > 0 else math.inf
    next_status = next_preview = next_down_check = time.monotonic()
    published_down: frozenset[str] = frozenset()
    health.set_state("ok")
    while not stop_requested():
        health.beat()
        perception = perception_reader.ring()
        record = perception.wait(last_seq, POLL_S) if perception is not None else None
        if perception is None:
            time.sleep(POLL_S)
        if record is not None:
            last_seq = record.stamp.seq
            health.count("dropped_perception", drops.observe(record.stamp.seq))
            try:
                latest_ns = time.monotonic_ns()
                latest, messages = perception_messages(record.payload, poses.latest(), latest_ns)
            except MessageError as error:
                health.count("bad_perception_records")
                per_record_log.warning("publisher: skipped perception record %d: %s", record.stamp.seq, error)
            else:
                for suffix, payload in messages.items():
                    outputs.put(suffix, payload)
                health.tick("detections")
        outputs.answer_queries(info)
        now = time.monotonic()
        if now >= next_preview and latest is not None:
            next_preview = now + preview_period
            jpeg = _preview(camera_reader.ring(), latest, config.outputs.preview_width, health)
            if jpeg is not None:
                outputs.put("preview", jpeg)
                health.tick("preview")
        supervisor = None
        if now >= next_down_check:  # a process seen dead changes the verdict now, not at the next period
            next_down_check = now + DOWN_CHECK_S
            supervisor = read_health(instance, [SUPERVISOR], config.supervisor)[SUPERVISOR]
            if down_processes(supervisor) != published_down:
                next_status = now
        if now >= next_status:
            next_status = now + status_period
            records = read_health(instance, [s.name for s in specs], config.supervisor)
            supervisor = supervisor or read_health(instance, [SUPERVISOR], config.supervisor)[SUPERVISOR]
            published_down = down_processes(supervisor)
            if supervisor is not None:  # absent when a process runs on its own (tests, debugging)
                records = with_process_table(records, process_table(supervisor))
                records[SUPERVISOR] = supervisor
            age = None if latest_ns is None else (time.monotonic_ns() - latest_ns) / 1e9
            outputs.put("status", encode_status(build_status(status_seq, config.vessel.name, records, specs,
                                                             latest, age)))
            status_seq += 1
            health.tick("status")


def down_processes(supervisor: HealthRecord | None) -> frozenset[str]:
    """The processes the supervisor's record says are not running."""
    return frozenset(name for name, process in process_table(supervisor).items() if not process.get("running"))


def _preview(camera: LatestRing | None, latest: DetectionsMsg, width: int, health: HealthReporter) -> bytes | None:
    """The preview of ``latest`` on its own camera frame if still in the ring, else the newest."""
    if camera is None:
        return None
    records = camera.recent(camera.slots)
    if not records or latest.camera_seq < 0:
        return None
    record = next((r for r in records if r.stamp.seq == latest.camera_seq), records[-1])
    try:
        return render_preview(decode_camera(record.payload).image, latest, width)
    except (RecordError, RuntimeError) as error:
        health.count("failed_previews")
        per_record_log.warning("publisher: no preview of camera frame %d: %s", record.stamp.seq, error)
        return None
