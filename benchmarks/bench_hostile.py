"""Hostile and damaged input, class by class, through the ``handctl`` CLI: prints a table.

Each probe class (``tests/helpers/hostile.py``: decompression bombs, stated sizes past the file
or the cap, flipped bytes under a CRC, lengths past the end, foreign schemas, unusable images,
pickled or random model files, nested JSON, out-of-range options, malformed profiles, NaN
readings) runs in its own process under a 3 GiB address-space cap, and the table gives its exit
status, the lines it printed on stderr, whether one was a traceback, its peak resident memory
and its wall time. The targets (issue 28): exit != 0 where the input is bad, at most two stderr
lines, no traceback, peak memory <= 1 GB, no hang. ``--kill`` adds a real-time take killed with
SIGKILL after 8 s: how much each stream lost before the kill (recovered with ``handctl
recover``).

Run: ``python benchmarks/bench_hostile.py [--light] [--kill] [--json FILE]``; ``--light``
leaves out the probes that load the networks (eval). ``--flip TAKE [--flips N]`` instead
flips one bit in the middle half of TAKE N times and recovers each copy: the share of messages
kept (target >= 95 % on a 20 s take). Timings depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the tests' helpers package

from handctl.session.reader import SessionReader  # noqa: E402
from handctl.session.recover import recover  # noqa: E402

from helpers.hostile import CLI_PROBES, REPO, SESSION_CLASSES, run_capped  # noqa: E402


def _base_take(work: Path) -> Path:
    take = work / "take.mcap"
    out = run_capped(
        [
            "record",
            "--duration",
            "2",
            "--scenario",
            "free",
            "--seed",
            "3",
            "--out",
            str(take),
            "-q",
        ],
        timeout_s=600,
    )
    if out.rc != 0:
        raise SystemExit(f"could not record the base take: {out.stderr.strip()}")
    return take


def _rows(light: bool) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, make in SESSION_CLASSES.items():
            folder = work / name.replace(" ", "_").replace(",", "")
            folder.mkdir()
            path = make(folder / "bad.mcap", np.random.default_rng(len(name)))
            for command in (
                ["inspect", str(path), "--snapshots", str(folder / "snap")],
                ["recover", str(path), "--out", str(folder / "fixed.mcap")],
            ):
                rows.append({"class": name, "command": command[0], **_run(command)})
        take = _base_take(work)
        for probe in CLI_PROBES:
            if light and probe.heavy:
                continue
            folder = work / f"probe{len(rows)}"
            folder.mkdir()
            args = probe.build(folder, take)
            rows.append({"class": probe.name, "command": args[0], **_run(args, folder, probe.env)})
    return rows


def _run(args: list[str], cwd: Path | None = None, env: tuple = ()) -> dict:
    out = run_capped(args, cwd=cwd, env=env)
    last = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else ""
    return {
        "exit": out.rc,
        "stderr_lines": out.stderr_lines,
        "traceback": out.traceback,
        "peak_rss_mb": round(out.peak_rss_mb, 1),
        "wall_s": round(out.wall_s, 2),
        "hung": out.timed_out,
        "last_line": last[:160],
    }


_KILL_CHILD = [sys.executable, "-m", "handctl.cli.main", "record", "--realtime", "-q", "-f"]


def _kill_take() -> dict:
    """A real-time take killed with SIGKILL after 8 s: seconds lost per stream before the kill."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "killed.mcap"
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        child = subprocess.Popen(
            [*_KILL_CHILD, "--duration", "60", "--out", str(path)],
            env=env,
            stderr=subprocess.DEVNULL,
        )
        # The take starts once the world is built (seconds); wait for the file's first chunk.
        deadline = time.monotonic() + 120
        while (
            not path.exists() or path.stat().st_size < 1_000_000
        ) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(8.0)
        killed_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait()
        report = recover(path, path.with_name("fixed.mcap"))
        with SessionReader(path.with_name("fixed.mcap")) as reader:
            lost = {
                topic: round((killed_ns - info.last_log_time_ns) / 1e9, 3)
                for topic, info in reader.topics().items()
                if info.last_log_time_ns is not None and not topic.startswith("/truth/")
            }
    return {"recover": report.summary()[0], "lost_before_kill_s": lost}


def _flips(take: Path, n: int) -> dict:
    """``n`` copies of ``take`` with one bit flipped in its middle half, each recovered: the
    share of messages kept (the target: >= 95 %)."""
    with SessionReader(take) as reader:
        total = sum(info.count for info in reader.topics().values())
    rng = np.random.default_rng(0)
    shares = []
    with tempfile.TemporaryDirectory() as tmp:
        src, out = Path(tmp) / "flipped.mcap", Path(tmp) / "fixed.mcap"
        data = bytearray(take.read_bytes())
        for _ in range(n):
            at = int(rng.integers(len(data) // 4, 3 * len(data) // 4))
            bit = 1 << int(rng.integers(8))
            data[at] ^= bit
            src.write_bytes(data)
            data[at] ^= bit
            shares.append(recover(src, out, overwrite=True).message_count / total)
    return {
        "messages": total,
        "flips": n,
        "worst_kept": min(shares),
        "mean_kept": float(np.mean(shares)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--light", action="store_true", help="leave out the eval probes")
    parser.add_argument("--kill", action="store_true", help="also kill -9 a real-time take")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    parser.add_argument(
        "--flip", type=Path, metavar="TAKE", help="only: flip one bit of TAKE's middle, recover"
    )
    parser.add_argument("--flips", type=int, default=20, help="how many flips for --flip")
    args = parser.parse_args()
    if args.flip is not None:
        print(json.dumps(_flips(args.flip, args.flips)))
        return
    rows = _rows(args.light)
    header = (
        f"{'class':42s} {'command':9s} {'exit':>4s} {'lines':>5s} {'tb':>3s} {'RSS MB':>7s} "
        f"{'s':>6s}  ok"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        ok = (
            not r["traceback"]
            and r["stderr_lines"] <= 2
            and r["peak_rss_mb"] <= 1024
            and not r["hung"]
        )
        print(
            f"{r['class'][:42]:42s} {r['command']:9s} {r['exit']:4d} {r['stderr_lines']:5d} "
            f"{'yes' if r['traceback'] else 'no':>3s} {r['peak_rss_mb']:7.0f} {r['wall_s']:6.1f}  "
            f"{'ok' if ok else 'FAIL'}"
        )
    result: dict = {"rows": rows}
    if args.kill:
        result["kill"] = _kill_take()
        print("kill -9 after 8 s of a real-time take:", json.dumps(result["kill"]))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
