#!/bin/sh
# The liveness table of docs/deadlocks.md, in the order it was run (resumable: rerun to continue).
set -e
OUT=benchmarks/results/liveness.jsonl
nice -n 10 python benchmarks/bench_deadlock.py --worlds maze empty paper_maze --agents 256 --seeds 0 1 2 3 4 --momentum on --out $OUT
nice -n 10 python benchmarks/bench_deadlock.py --worlds maze --agents 1024 --seeds 1 --momentum on --out $OUT
nice -n 10 python benchmarks/bench_deadlock.py --worlds maze empty paper_maze --agents 256 --seeds 0 1 2 3 4 --momentum off --out $OUT
nice -n 10 python benchmarks/bench_deadlock.py --worlds empty paper_maze --agents 1024 --seeds 1 --momentum on --out $OUT
