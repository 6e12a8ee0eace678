"""Suite-wide settings.

Hypothesis runs derandomized by default, so the property and fuzz tests check the same examples
on every run and a CI result never depends on luck. ``HYPOTHESIS_PROFILE=explore`` searches new
random examples (more of them) — run it locally after touching a parser or a loader; a failure it
finds is printed with the example to add as a regression test.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("default", derandomize=True)
settings.register_profile("explore", derandomize=False, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


ICVL_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "icvl"
"""The ICVL labels in ../shared beside the checkout (tests and benchmarks only)."""


@pytest.fixture(scope="session")
def icvl_fingers() -> str:
    """``sim.fingers`` driving the simulated fingers with real ICVL motion from ../shared.

    Held-out real motion for the tests that hold the shipped models to accuracy targets on it
    (the glove base is fitted on the motion library only; the depth weights' earlier runs saw
    ICVL-driven renders, their last run library ones). Skips when ../shared is absent.
    """
    if not ICVL_DIR.is_dir():
        pytest.skip(f"ICVL labels absent ({ICVL_DIR}): no held-out real finger motion")
    return f"icvl:{ICVL_DIR}"
