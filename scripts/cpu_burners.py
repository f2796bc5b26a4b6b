"""Run a command while other processes keep the CPU cores busy (``make test-busy``).

``python scripts/cpu_burners.py --count 2 -- make test-repeat N=3`` starts two processes that
spin at normal priority, runs the command, stops the burners however the command ends, and
exits with the command's status. The suite must pass like this: a CI machine or a laptop is
rarely idle.
"""

from __future__ import annotations

import argparse
import multiprocessing
import subprocess
import sys


def _burn() -> None:
    """Spin on one core until terminated."""
    x = 0
    while True:
        x = (x * 1_103_515_245 + 12_345) & 0xFFFFFFFF


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2, help="busy processes (default 2, one per core here)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command to run, after --")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    if args.count < 1:
        parser.error(f"--count must be at least 1, got {args.count}")
    burners = [multiprocessing.Process(target=_burn, daemon=True) for _ in range(args.count)]
    for b in burners:
        b.start()
    print(f"cpu_burners: {args.count} busy processes ({', '.join(str(b.pid) for b in burners)})", flush=True)
    try:
        return subprocess.call(command)
    except KeyboardInterrupt:
        return 130
    finally:
        for b in burners:
            b.terminate()
        for b in burners:
            b.join(timeout=5)
        print("cpu_burners: stopped", flush=True)


if __name__ == "__main__":
    sys.exit(main())
