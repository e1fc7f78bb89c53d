"""Open a zenoh session the way the configuration says: mode, listen and connect endpoints,
multicast scouting (off by default: a vessel's network is known, and tests must stay on loopback)
and shared memory.

Shared memory (``[zenoh] shared_memory``) is off by default, unlike in zenoh: there, the first
large message (over 3 KiB) to a subscriber on the same computer maps a 16 MiB pool and starts two
threads, at any time in a run, which the pipeline benchmark saw as a 24 MB step in the publisher's
RSS after 80 s. Our messages are small and few (tens of kB at the frame rate), so copying them
over loopback costs less than the pool holds.

Open sessions inside the process that uses them (zenoh is not fork-safe) and close them
explicitly (``with open_session(...)``): a session finalised at interpreter exit can hang it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

from edge_runtime.config import ZenohConfig


def zenoh_config(mode: str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 multicast_scouting: bool = False, shared_memory: bool = False) -> zenoh.Config:
    """A zenoh ``Config`` with only what usv-edge decides; everything else is zenoh's default."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    config.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    return config


def open_session(section: ZenohConfig) -> zenoh.Session:
    """The runtime's session, from ``[zenoh]``; a bad endpoint (port in use, bad address) raises
    ``RuntimeError`` naming the endpoints and the field to change."""
    config = zenoh_config(section.mode, section.listen, section.connect, section.multicast_scouting,
                          section.shared_memory)
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        raise RuntimeError(
            f"cannot open the zenoh session (mode {section.mode}, listen {list(section.listen)}, connect "
            f"{list(section.connect)}): {error}; check [zenoh] listen / connect (is the port already in use?)"
        ) from None
