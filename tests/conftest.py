"""Suite-wide settings.

Hypothesis runs derandomized by default, so the property and fuzz tests check the same examples
on every run and a CI result never depends on luck. ``HYPOTHESIS_PROFILE=explore`` searches new
random examples (more of them) — run it locally after touching a parser or a loader; a failure it
finds is printed with the example to add as a regression test.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("default", derandomize=True)
settings.register_profile("explore", derandomize=False, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
