"""The clock estimator: offset and drift through latency jitter, restarts, live use."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.recording.clock_sync import ClockSync

NS = 1_000_000_000


def simulate(
    rng: np.random.Generator,
    *,
    seconds: float,
    rate_hz: float,
    offset_s: float,
    drift_ppm: float,
    latency_ms: float,
    jitter_ms: float,
    late_fraction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Device stamps and host arrival times (int64 ns) of a device whose clock runs
    ``drift_ppm`` fast, with an exponential latency tail and a few very late readings."""
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    device = np.round((offset_s + t * (1 + drift_ppm * 1e-6)) * NS).astype(np.int64)
    latency = latency_ms * 1e-3 + rng.exponential(jitter_ms * 1e-3, t.size)
    late = rng.random(t.size) < late_fraction
    latency[late] += rng.uniform(0.05, 0.4, late.sum())  # a busy host, now and then
    host = np.round((1000.0 + t + latency) * NS).astype(np.int64)
    return device, host


@pytest.mark.parametrize("drift_ppm", [-45.0, 0.0, 30.0])
def test_drift_and_offset_are_recovered_through_jitter(drift_ppm: float) -> None:
    rng = np.random.default_rng(7)
    device, host = simulate(
        rng,
        seconds=60,
        rate_hz=100,
        offset_s=12.5,
        drift_ppm=drift_ppm,
        latency_ms=2.0,
        jitter_ms=1.5,
        late_fraction=0.02,
    )
    sync = ClockSync()
    sync.add_many(device, host)
    est = sync.estimate()
    assert est is not None and est.samples == device.size
    assert est.drift_ppm == pytest.approx(drift_ppm, abs=2.0)
    # The envelope sits on the smallest latency (2 ms), not on the mean (3.5 ms and a tail).
    true_offset = round((1000.0 - 12.5 + 2e-3) * NS)
    assert abs(est.offset_ns - true_offset) < 0.2e-3 * NS
    mapped = est.to_host_ns(device) - host
    assert np.median(mapped) < 0 and np.percentile(np.abs(mapped), 50) < 3e-3 * NS
    assert 0.5e-3 * NS < est.excess_latency_ns < 20e-3 * NS
    assert est.jitter_ns > 0.5e-3 * NS


def test_late_readings_do_not_tilt_the_estimate() -> None:
    # A host that gets busy towards the end delivers a third of its readings late: a
    # least-squares fit of all pairs tilts, the lower envelope does not.
    rng = np.random.default_rng(3)
    device, host = simulate(
        rng, seconds=30, rate_hz=100, offset_s=0.0, drift_ppm=0.0, latency_ms=1.0, jitter_ms=0.3
    )
    host = host.copy()
    late = np.zeros(host.size, dtype=bool)
    late[-1000:] = rng.random(1000) < 0.3
    host[late] += (rng.uniform(0.01, 0.1, late.sum()) * NS).astype(np.int64)
    naive = np.polyfit(device - device[0], (host - device).astype(float), 1)[0] * 1e6
    sync = ClockSync()
    sync.add_many(device, host)
    est = sync.estimate()
    assert est is not None and est.drift_ppm is not None
    assert abs(naive) > 100  # what the naive fit believes
    assert abs(est.drift_ppm) < 3


def test_a_restarted_device_clock_starts_a_new_segment() -> None:
    rng = np.random.default_rng(1)
    d1, h1 = simulate(
        rng, seconds=5, rate_hz=60, offset_s=500, drift_ppm=30, latency_ms=1, jitter_ms=0.5
    )
    d2, h2 = simulate(
        rng, seconds=5, rate_hz=60, offset_s=0.1, drift_ppm=30, latency_ms=1, jitter_ms=0.5
    )
    h2 = h2 + (h1[-1] - h2[0]) + 2 * NS  # replugged 2 s later, its clock back near zero
    sync = ClockSync()
    sync.add_many(d1, h1)
    sync.add_many(d2, h2)
    segments = sync.segments()
    assert len(segments) == 2
    assert [s.samples for s in segments] == [d1.size, d2.size]
    last = sync.estimate()
    assert last is not None and last.ref_device_ns == d2[0]
    record = sync.to_dict()
    assert record is not None and record["segments"] == 2 and len(record["earlier"]) == 1
    # An explicit new segment (reconnect) too.
    sync.new_segment()
    sync.add(int(d2[-1]) + 1000, int(h2[-1]) + 1000)
    assert len(sync.segments()) == 3


def test_live_estimates_and_bounded_memory() -> None:
    sync = ClockSync(window_s=0.01, max_windows=64)
    assert sync.estimate() is None and sync.to_dict() is None
    rng = np.random.default_rng(5)
    device, host = simulate(
        rng, seconds=20, rate_hz=200, offset_s=3, drift_ppm=-20, latency_ms=0.5, jitter_ms=0.2
    )
    for i, (d, h) in enumerate(zip(device.tolist(), host.tolist(), strict=True)):
        sync.add(d, h)
        if i == 50:
            early = sync.estimate()
            assert early is not None and early.samples == 51
    est = sync.estimate()
    assert est is not None
    assert est.windows <= 65  # windows merged pairwise as the take grew
    assert est.drift_ppm == pytest.approx(-20, abs=3)


def test_drift_is_unknown_until_three_windows() -> None:
    sync = ClockSync(window_s=1.0)
    sync.add(0, 5 * NS)
    sync.add(NS // 2, 5 * NS + NS // 2)
    est = sync.estimate()
    assert est is not None and est.drift_ppm is None and est.to_dict()["drift_ppm"] is None
    with pytest.raises(ValueError):
        ClockSync(window_s=0)
