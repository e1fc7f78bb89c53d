"""Everything that crosses a process boundary, in one place: the sensor records of the camera and
radar rings (``records``), the perception frame and the zenoh messages (``messages``), the pose
record of the vessel ring (``pose``) and the health records (``health``). Drivers, perception,
outputs and the MAVLink bridge import these; none imports another's internals to read its data.
runtime/streams.py says which ring carries which record.
"""
