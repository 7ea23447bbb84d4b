"""The soak of the safety claim (``maicbf_env.soak``): runs or resumes it and writes
``benchmarks/results/soak_journal.jsonl`` and ``benchmarks/results/soak.json``.

    nice -n 10 python benchmarks/soak.py --budget-s 2700
    python benchmarks/soak.py --summary
"""

import pathlib
import sys

from maicbf_env.soak import main

if __name__ == "__main__":
    sys.exit(main(results=pathlib.Path(__file__).resolve().parent / "results"))
