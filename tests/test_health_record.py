"""The health record is typed and its decoder strict: a malformed record is refused naming the field,
never read with fallbacks."""

from __future__ import annotations

import dataclasses
import json
import logging

import pytest
from helpers import new_instance

from edge_runtime.interfaces.health import HealthRecord, decode_health, encode_health
from edge_runtime.interfaces.messages import MessageError
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import HealthReporter, read_health, with_process_table
from edge_runtime.runtime.shm import LatestRing, unlink_instance
from edge_runtime.runtime.stamps import Stamp

GOOD = HealthRecord("perception", "degraded", "radar_lost", 42, 123, {"skipped_camera": 3}, {"frames": 9.5},
                    {"inference": {"p50": 30.0, "p99": 45.0}}, 88.5, 210.0, {"model": {"precision": "fp32"}})


def test_a_record_round_trips_and_every_field_is_checked() -> None:
    assert decode_health(encode_health(GOOD)) == GOOD
    plain = json.loads(encode_health(GOOD))
    for change, message in [
        ({"state": "fine"}, "health record.state: expected one of ['starting', 'ok', 'degraded', 'failed'], got 'fine'"),
        ({"pid": "42"}, "health record.pid: expected an integer or null, got '42'"),
        ({"counters": {"skipped_camera": 1.5}}, "health record.counters.skipped_camera: expected an integer"),
        ({"latency_ms": {"inference": {"p50": "fast"}}}, "health record.latency_ms.inference.p50: expected a finite"),
        ({"extra": []}, "health record.extra: expected a JSON object"),
    ]:
        with pytest.raises(MessageError) as error:
            decode_health(json.dumps({**plain, **change}))
        assert message in str(error.value)
    del plain["rss_mb"]
    with pytest.raises(MessageError, match=r"health record\.rss_mb: missing"):
        decode_health(json.dumps(plain))


def test_a_malformed_record_in_the_ring_is_refused_and_said_once(caplog: pytest.LogCaptureFixture) -> None:
    instance = new_instance()
    try:
        ring = LatestRing(streams.health_ring(instance, "odd"), streams.HEALTH_SLOT_BYTES, streams.HEALTH.slots,
                          create=True)
        ring.write(json.dumps({"name": "odd", "state": "ok"}).encode(), Stamp.now(0))
        with caplog.at_level(logging.WARNING):
            assert read_health(instance, ["odd"]) == {"odd": None}
            assert read_health(instance, ["odd"]) == {"odd": None}
        refusals = [r.getMessage() for r in caplog.records if "health record of odd refused" in r.getMessage()]
        assert len(refusals) == 1 and "health record.reason: missing" in refusals[0]
        reporter = HealthReporter(instance, "worker")
        reporter.extra["rtt_ms"] = float("nan")  # not JSON: the record still goes out, saying what was left out
        reporter.count("frames", 2)
        reporter.publish()
        record = read_health(instance, ["worker"])["worker"]
        assert record.counters == {"frames": 2} and "left out" in record.extra["error"]
        assert isinstance(record, HealthRecord) and record.name == "worker" and record.age_s is not None
        reporter.close()
        ring.close()
    finally:
        unlink_instance(instance)


def test_the_supervisor_table_corrects_the_typed_records() -> None:
    """A process seen dead is failed at once, a restarted one starting until its new pid reports;
    what else the last record said stays."""
    last = dataclasses.replace(GOOD, age_s=0.1)
    table = {"perception": {"pid": 43, "running": True, "restarts": 1, "last_exit": "killed by signal SIGKILL"},
             "mavlink": {"pid": None, "running": False, "restarts": 2, "last_exit": "exit code 1"},
             "sensors": {"pid": None, "running": False, "restarts": 0, "last_exit": None}}
    records = {"perception": last, "mavlink": dataclasses.replace(GOOD, name="mavlink"), "sensors": None,
               "publisher": None}
    corrected = with_process_table(records, table)
    restarted = corrected["perception"]
    assert (restarted.state, restarted.pid) == ("starting", 43) and "restarted as pid 43" in restarted.reason
    assert restarted.counters == GOOD.counters and restarted.age_s == 0.1
    down = corrected["mavlink"]
    assert (down.state, down.pid, down.rates_hz) == ("failed", None, {})
    assert down.reason == "down (exit code 1); 2 restarts so far" and down.counters == GOOD.counters
    never = corrected["sensors"]  # down before it ever reported
    assert isinstance(never, HealthRecord) and (never.name, never.state, never.pid) == ("sensors", "failed", None)
    assert never.reason == "down (not running); 0 restarts so far"
    assert corrected["publisher"] is None and records["perception"] is last  # not in the table; input untouched
