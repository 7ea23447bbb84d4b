"""Mean (worst) table from ``screen_ma_icbf.py`` output lines .

    python benchmarks/screen_table.py runs/eval/*.txt

Groups the lines by (world, n, checkpoint) and prints one markdown row each: triggers, modified
agent-steps, correction sum, reach, deadlocks, collision avoidance %, input violations, over the
seeds found (worst = the largest count / the smallest reach or avoidance).
"""

from __future__ import annotations

import re
import sys
from collections import defaultdict

LINE = re.compile(
    r"^(\w+) n=(\d+)\s+(\S+) s(\d+): trig\s+(\d+) mod\s+(\d+) corr\s+([\d.]+) reach ([\d.]+) "
    r"dl (\d+) ca ([\d.]+) iv (\d+)"
)


def main(paths) -> int:
    groups = defaultdict(dict)
    for p in paths:
        for line in open(p):
            m = LINE.match(line.strip())
            if m:
                w, n, ck, s = m.group(1), int(m.group(2)), m.group(3), int(m.group(4))
                groups[(w, n, ck)][s] = [float(m.group(k)) for k in range(5, 12)]
    print(
        "| world | n | controller + wrapper | seeds | mpc_icbf_triggers | filter_modified | correction_sum | "
        "reach_rate | deadlocks | collision_avoidance_pct | input_violations |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for (w, n, ck), rows in sorted(groups.items()):
        seeds = sorted(rows)
        cols = list(zip(*[rows[s] for s in seeds]))
        mean = [sum(c) / len(c) for c in cols]
        worst = [max(c) for c in cols]
        worst[3], worst[5] = min(cols[3]), min(cols[5])
        cells = [
            f"{mean[0]:.0f} ({worst[0]:.0f})",
            f"{mean[1]:.0f}",
            f"{mean[2]:.1f}",
            f"{mean[3]:.3f} ({worst[3]:.3f})",
            f"{mean[4]:.1f} ({worst[4]:.0f})",
            f"{mean[5]:.2f} ({worst[5]:.2f})",
            f"{mean[6]:.0f} ({worst[6]:.0f})",
        ]
        print(f"| {w} | {n} | {ck} | {','.join(map(str, seeds))} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
