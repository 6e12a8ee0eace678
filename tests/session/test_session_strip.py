"""Copying a session without its ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.errors import HandctlError
from handctl.session.reader import SessionReader
from handctl.session.strip import strip_truth
from handctl.session.writer import SessionWriter

from helpers.session_factories import one_of_each


def test_strip_keeps_sensors_and_drops_truth(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    src = tmp_path / "src.mcap"
    items = one_of_each(rng)
    with SessionWriter(src) as w:
        w.add_json_metadata("truth", {"secret": 1})
        w.add_json_metadata("trunk", {"q_G_Bt": [1, 0, 0, 0]})
        for i, (topic, sample) in enumerate(items):
            w.write(topic, sample, 1_000 + i)
    dst = strip_truth(src, tmp_path / "dst.mcap")
    with SessionReader(dst) as r:
        topics = set(r.topics())
        assert topics == {t for t, _ in items if not t.startswith("/truth")}
        assert "truth" not in r.metadata() and r.json_metadata("trunk") == {"q_G_Bt": [1, 0, 0, 0]}
        got = {s.topic: s for s in r.samples()}
    for i, (topic, sample) in enumerate(items):
        if topic in got:
            assert got[topic].log_time_ns == 1_000 + i
            assert type(got[topic].value) is type(sample)
    with pytest.raises(HandctlError):
        strip_truth(src, dst)  # refuses to overwrite
