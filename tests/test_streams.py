"""The stream table: its start-up check refuses configurations whose rings cannot work, the docs are
generated from it, and no ring is opened except through it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from helpers import new_instance

from edge_runtime.config import config_from_toml
from edge_runtime.runtime import streams
from edge_runtime.runtime.preflight import StartupError, check_rings
from edge_runtime.runtime.processes import PROCESSES, enabled_processes
from edge_runtime.runtime.shm import SHM_DIR, RingReader, unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.streams import StreamError, check_streams

ROOT = Path(__file__).resolve().parents[1]
PLENTY = 1 << 40


def running(config) -> list[str]:
    return [spec.name for spec in enabled_processes(config)]


def test_the_default_configuration_passes_and_says_what_the_rings_take() -> None:
    config = config_from_toml("")
    total = check_streams(config, running(config), free_bytes=PLENTY)
    camera = streams.CAMERA.slot_size(config) * streams.CAMERA.slots
    assert camera < total < camera + 50e6  # the camera ring dominates; the rest is a few MB
    with pytest.raises(StreamError, match=r"need \d+\.\d MB of shared memory .* has 1\.0 MB free.*width/height"):
        check_streams(config, running(config), free_bytes=1_000_000)


def test_a_stream_read_without_a_writer_is_refused_naming_both() -> None:
    config = config_from_toml("")
    with pytest.raises(StreamError, match=r"stream perception is read by publisher, mavlink but none of its writers "
                                          r"\(perception\)"):
        check_streams(config, ["sensors", "publisher", "mavlink"], free_bytes=PLENTY)
    with pytest.raises(StreamError, match="stream camera: written by sensors and camera at once"):
        check_streams(config, ["sensors", "camera", "perception", "publisher"], free_bytes=PLENTY)


def test_perception_needs_a_camera_or_a_radar_but_not_both() -> None:
    radar_only = config_from_toml('[camera]\ndriver = "none"\n[radar]\ndriver = "radar_csv"\n'
                                  '[radar.radar_csv]\npath = "somewhere"\n')
    check_streams(radar_only, running(radar_only), free_bytes=PLENTY)
    nothing = config_from_toml('[camera]\ndriver = "none"\n[radar]\ndriver = "none"\n', "vessel.toml")
    with pytest.raises(StartupError, match=r"vessel.toml: perception reads camera or radar and none of them is "
                                           "written under this configuration: enable a camera or a radar driver"):
        check_rings(nothing)


def test_the_process_table_and_the_stream_table_agree() -> None:
    names = {spec.name for spec in PROCESSES}
    for stream in streams.DATA_STREAMS:
        assert set(stream.writers + stream.readers + stream.optional_readers) <= names, stream.name
        assert stream.slots >= stream.history
    by_name = {spec.name: spec for spec in PROCESSES}
    assert [s.name for s in by_name["perception"].reads] == ["camera", "radar"]
    assert [s.name for s in by_name["mavlink"].writes] == ["vessel"]
    assert "publisher" in streams.VESSEL.optional_readers


def test_the_interfaces_doc_holds_the_generated_stream_table() -> None:
    doc = (ROOT / "docs" / "interfaces.md").read_text()
    assert streams.with_ring_section(doc) == doc, (
        "docs/interfaces.md's stream table is out of date: run `python -m edge_runtime.runtime.streams`")
    for stream in streams.STREAMS:
        assert f"| `{stream.name}` |" in doc


def test_the_readme_diagram_shows_every_stream_and_only_those() -> None:
    readme = (ROOT / "README.md").read_text()
    diagram = readme.split("## Architecture at a glance", 1)[1].split("```")[1]
    shown = set(re.findall(r"\[([a-z_-]+)\]", diagram))
    assert shown == {s.name for s in streams.DATA_STREAMS}
    assert re.search(r"▲ \[vessel\].*\n.*mavlink/bridge", diagram)  # the pose goes up from the bridge


def test_no_ring_is_named_outside_the_table() -> None:
    allowed = {ROOT / "edge_runtime" / "runtime" / name for name in ("shm.py", "streams.py")}
    offenders = []
    for path in (ROOT / "edge_runtime").rglob("*.py"):
        if path in allowed:
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"ring_name\(|LatestRing\(\s*['\"]|RingReader\(\s*ring_name", line):
                offenders.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert not offenders, "open rings through runtime/streams.py:\n" + "\n".join(offenders)


def test_a_reader_attaches_when_the_writer_comes_and_survives_a_foreign_file(caplog) -> None:
    instance = new_instance()
    try:
        reader = streams.reader(streams.VESSEL, instance)
        assert reader.ring() is None  # no writer yet: no ring, no error
        (SHM_DIR / f"usv-{instance}-vessel").write_bytes(b"not a ring" * 10)
        assert reader.ring() is None and "not a usv-edge ring" in reader.problem
        assert reader.ring() is None
        assert sum("not a usv-edge ring" in r.message for r in caplog.records) == 1  # said once, not per look
        (SHM_DIR / f"usv-{instance}-vessel").unlink()
        writer = streams.open_writer(streams.VESSEL, instance)
        writer.write(b"{}", Stamp.now(0))
        ring = reader.ring()
        assert ring is not None and ring.latest().payload == b"{}" and reader.problem == ""
        with pytest.raises(ValueError, match="stream camera is sized from the configuration"):
            streams.open_writer(streams.CAMERA, instance)
        reader.close()
        writer.close()
        with RingReader(streams.health_ring(instance, "nobody")) as health:
            assert health.ring() is None
    finally:
        unlink_instance(instance)
