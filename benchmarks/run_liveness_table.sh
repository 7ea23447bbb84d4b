#!/bin/sh
# The liveness runs of docs/deadlocks.md, in the order they were run on the shared 2-core machine
# (resumable: rerun to continue; cells already in a results file are skipped).  One cell per call,
# interleaved so that whatever finishes before the deadline covers the worlds evenly:
#   this branch, nominal keep_right 0.15 (bench default), momentum on, every world -> liveness.jsonl
#   main's code (MAIN=checkout of main, plain nominal), momentum on, maze          -> liveness_main.jsonl
#   this branch, momentum off, maze                                                -> liveness.jsonl
# 256 agents only: at the machine's load a 256-agent episode cost 2-5 min; a 1024-agent maze
# episode of the default 16,000 steps about an hour.
OUT=benchmarks/results/liveness.jsonl
B="nice -n 10 python benchmarks/bench_deadlock.py --agents 256 --quiet"
for s in 0 1 2 3 4; do
  $B --worlds maze --seeds $s --momentum on --out $OUT
  [ -n "$MAIN" ] && (cd "$MAIN" && PYTHONPATH="$MAIN" nice -n 10 python benchmarks/bench_deadlock.py --agents 256 --quiet \
      --worlds maze --seeds $s --momentum on --policy-kw --out "$OLDPWD/benchmarks/results/liveness_main.jsonl")
  $B --worlds empty --seeds $s --momentum on --out $OUT
  $B --worlds paper_maze --seeds $s --momentum on --out $OUT
  $B --worlds maze --seeds $s --momentum off --out $OUT
done
