"""Speed and accuracy benchmarks; `python -m benchmarks` runs them all and writes BENCHMARKS.md."""
