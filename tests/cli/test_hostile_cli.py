"""Bad command-line input, class by class (``tests/helpers/hostile.py``), each in a subprocess
under a memory cap: exit != 0, at most two lines on stderr, no traceback, peak memory under
1 GB, no hang. The probes that load the networks (eval) run under ``-m slow``."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers.hostile import CLI_PROBES, Probe, run_capped


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("probe") / "take.mcap"
    args = ["record", "--duration", "1", "--scenario", "free", "--out", str(path), "-q"]
    out = run_capped(args, timeout_s=600)
    assert out.rc == 0, out.stderr
    return path


def _params() -> list:
    return [
        pytest.param(p, id=p.name, marks=[pytest.mark.slow] if p.heavy else []) for p in CLI_PROBES
    ]


@pytest.mark.parametrize("probe", _params())
def test_bad_input_is_one_line_under_a_memory_cap(probe: Probe, take: Path, tmp_path: Path):
    out = run_capped(probe.build(tmp_path, take), cwd=tmp_path, env=probe.env)
    assert not out.timed_out, "hung"
    assert not out.traceback, out.stderr
    assert out.rc != 0, out.stderr
    assert out.stderr_lines <= 2, out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("error: "), out.stderr
    assert out.peak_rss_mb <= 1024, f"peak {out.peak_rss_mb:.0f} MB"
    assert "pickle executed" not in out.stdout + out.stderr
