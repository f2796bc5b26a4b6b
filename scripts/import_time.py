"""What ``import jenga_viz`` costs, checkout against checkout: docs/envs.md's *Import time*.

``.venv/bin/python scripts/import_time.py --runs 31 /path/to/before /path/to/after``
runs ``python -X importtime -c STATEMENT`` for each checkout (its folder first on
``PYTHONPATH``), interleaved so that a change of load hits every case alike, and prints the
median and range of the top-level modules' cumulative import time. The cases: ``import
jenga_viz`` for every checkout, then ``import jenga_viz, gymnasium`` and ``import numpy`` for
the last one.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile


def import_ms(root: str, statement: str) -> float:
    """Milliseconds ``statement`` took to import its top-level modules (``-X importtime``)."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-c", statement], capture_output=True, text=True,
                          cwd=tempfile.gettempdir(), env={**os.environ, "PYTHONPATH": root}, check=True)
    wanted = {name.strip() for name in statement.removeprefix("import ").split(",")}
    total = 0
    for line in done.stderr.splitlines()[1:]:  # "import time: self [us] | cumulative | imported package"
        _, cumulative, module = line.split("|")
        if not module.startswith("  ") and module.strip() in wanted:  # top level: not indented
            total += int(cumulative)
    return total / 1000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkouts", nargs="+", help="repository folders, before first")
    parser.add_argument("--runs", type=int, default=31)
    args = parser.parse_args(argv)
    last = args.checkouts[-1]
    cases = [(root, "import jenga_viz") for root in args.checkouts]
    cases += [(last, "import jenga_viz, gymnasium"), (last, "import numpy")]
    times: dict[tuple[str, str], list[float]] = {case: [] for case in cases}
    for _ in range(args.runs):
        for case in cases:
            times[case].append(import_ms(*case))
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"median of {args.runs} interleaved runs; load average now {' '.join(load)}")
    for (root, statement), ms in times.items():
        print(f"  {statement:30s} {root:30s} {statistics.median(ms):6.1f} ms  ({min(ms):.0f}-{max(ms):.0f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
