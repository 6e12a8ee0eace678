"""Ctrl-C and SIGTERM end a live take cleanly: a complete, indexed file, marked interrupted.

The take runs in a subprocess through the CLI, on the emulated rig with synthetic sources and
``--duration 0`` (a live rig records until stopped), so the signal reaches a real recorder with
device and emulator threads running.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from handctl.session.reader import SessionReader

REPO = Path(__file__).resolve().parents[2]
RIG = REPO / "configs" / "rig" / "emulated.toml"


def start_take(out: Path) -> subprocess.Popen[str]:
    sets = [
        "devices.depth_camera.enabled=false",
        "devices.truth.enabled=false",
        *(
            f"emulators.{n}.source='synthetic'"
            for n in ("imu_head", "imu_upper_arm", "imu_forearm")
        ),
        "emulators.glove.source='synthetic'",
    ]
    args = [sys.executable, "-m", "handctl.cli.main", "record", "--rig", str(RIG)]
    args += ["--duration", "0", "--out", str(out), "-q"]
    for item in sets:
        args += ["--set", item]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_signal_ends_an_open_ended_take_with_a_complete_file(
    tmp_path: Path, sig: signal.Signals
) -> None:
    out = tmp_path / "live.mcap"
    proc = start_take(out)
    try:
        # Wait until the take is under way (the file grows), then record about 1.5 s more.
        deadline = time.monotonic() + 30
        while not (out.exists() and out.stat().st_size > 20_000):
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "the take did not start"
            time.sleep(0.05)
        time.sleep(1.5)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert f"{sig.name}: ending the take" in err and "(interrupted)" in err
    with SessionReader(out) as reader:
        recording = reader.json_metadata("recording")
        topics = reader.topics()
    assert recording["interrupted"] is True and recording["realtime"] is True
    assert recording["duration_s"] > 1.0
    for topic in ("/imu/head", "/imu/upper_arm", "/imu/forearm", "/glove/raw"):
        assert topics[topic].count == recording["messages"][topic] > 50
    assert all(not d["faults"] for d in recording["devices"].values()), recording["devices"]
