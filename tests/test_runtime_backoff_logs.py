"""The one back-off policy and the rate-limited log lines every runtime process uses."""

from __future__ import annotations

import io
import logging

import pytest

from edge_runtime.runtime.backoff import Backoff
from edge_runtime.runtime.logs import FloodFilter, RateLimitedLog, RateLimiter


def test_backoff_doubles_to_its_cap():
    backoff = Backoff(0.5, 4.0)
    assert [backoff.failed(now=t) for t in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]


def test_backoff_resets_after_a_stable_period_only():
    backoff = Backoff(0.5, 10.0, stable_s=30.0)
    for t in range(5):
        backoff.failed(now=t)
    backoff.succeeded(now=10.0)
    assert backoff.failed(now=20.0) == 10.0  # up 10 s: not stable, still at the cap
    backoff.succeeded(now=30.0)
    assert backoff.failed(now=61.0) == 0.5  # up 31 s: the earlier failures are forgotten


def test_backoff_jitter_only_shortens_and_bad_settings_are_refused():
    backoff = Backoff(1.0, 8.0, jitter=0.5)
    delays = [backoff.failed(now=0) for _ in range(20)]
    assert all(4.0 <= d <= 8.0 for d in delays[4:]) and len(set(delays)) > 1
    with pytest.raises(ValueError, match="initial_s"):
        Backoff(5.0, 1.0)


def test_rate_limiter_counts_what_it_holds_back():
    limiter = RateLimiter(window_s=10.0, burst=2)
    results = [limiter.allow("k", now=t * 0.01) for t in range(100)]
    assert [passed for passed, _ in results].count(True) == 2
    assert limiter.held_back() == 98
    assert limiter.allow("k", now=10.5) == (True, 98)
    assert limiter.allow("other", now=10.5) == (True, 0)


def _logger(name: str) -> tuple[logging.Logger, io.StringIO, logging.Handler]:
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    logger = logging.getLogger(name)
    logger.handlers[:] = [handler]
    logger.propagate = False
    logger.setLevel(logging.INFO)
    return logger, stream, handler


def test_rate_limited_log_writes_one_line_per_window_with_the_count():
    logger, stream, _ = _logger("test.limited")
    limited = RateLimitedLog(logger, window_s=0.2)
    for i in range(500):
        limited.warning("bad packet %d", i)
    limited.limiter._windows["bad packet %d"][0] -= 1.0  # the window has passed
    limited.warning("bad packet %d", 500)
    lines = stream.getvalue().splitlines()
    assert lines == ["bad packet 0", "bad packet 500 (... 499 more in the last 0.2 s)"]


def test_flood_filter_lets_a_burst_through_and_counts_the_rest():
    logger, stream, handler = _logger("test.flood")
    handler.addFilter(FloodFilter(window_s=60.0, burst=3))
    for i in range(1000):
        logger.warning("frame %d is bad", i)
    logger.info("info is never held back")
    logger.warning("another message passes")
    assert stream.getvalue().splitlines() == ["frame 0 is bad", "frame 1 is bad", "frame 2 is bad",
                                              "info is never held back", "another message passes"]
