"""Copy a session without its simulation ground truth: what a real rig would have recorded.

The no-leak tests run calibration, training and fusion on such a copy and expect the same
result as on the original; a user can also share a simulated take without its answers.
"""

from __future__ import annotations

from pathlib import Path

from handctl.session.reader import SessionReader
from handctl.session.topics import is_truth_topic
from handctl.session.writer import SessionWriter

__all__ = ["TRUTH_RECORDS", "strip_truth"]

TRUTH_RECORDS: frozenset[str] = frozenset({"truth"})
"""Metadata records that hold ground truth."""


def strip_truth(src: str | Path, dst: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``dst``: every readable topic of ``src`` except ``/truth/*``, with the same log
    times, and every metadata record except :data:`TRUTH_RECORDS`.

    Raises
    ------
    SessionFormatError
        ``src`` is not a readable session.
    HandctlError
        ``dst`` exists (without ``overwrite``) or cannot be written.
    """
    dst = Path(dst)
    with SessionReader(src) as reader:
        topics = [t for t in reader.topics() if not is_truth_topic(t)]
        records = {k: v for k, v in reader.metadata().items() if k not in TRUTH_RECORDS}
        with SessionWriter(dst, overwrite=overwrite) as writer:
            for name, mapping in records.items():
                writer.add_metadata(name, mapping)
            for sample in reader.samples(topics):
                writer.write(sample.topic, sample.value, sample.log_time_ns)
    return dst
