"""Benchmark: how long each ``mta-*`` command takes to print ``--help``, against importing torch + Lightning.

Run ``python benchmarks/bench_startup.py [--repeats 3]``. Each measurement is a fresh Python process (the cost a
user pays at the prompt), timed from start to exit; the best of ``--repeats`` runs is reported, so a busy
machine inflates the figures less. In the same run it times ``python -c "import torch, lightning"``, the floor
a command would pay if it imported them before Hydra parsed its arguments, and prints each command's ratio to
it. It also reports whether ``--help`` left torch or Lightning imported (it must not: the commands import them
only inside their work, after Hydra has parsed the arguments). The target is < 3 s per command.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

COMMANDS = {"mta-train": "mta_plugin.cli.train", "mta-eval": "mta_plugin.cli.evaluate",
            "mta-export": "mta_plugin.cli.export", "mta-inspect": "mta_plugin.cli.inspect",
            "mta-cache-text": "mta_plugin.cli.cache_text"}

# Runs the command's `--help` in this process, then says which heavy modules it left imported.
PROBE = """
import runpy, sys
sys.argv = [sys.argv[1], "--help"]
try:
    runpy.run_module(sys.argv[0], run_name="__main__")
except SystemExit:
    pass
print("HEAVY:", sorted(m for m in ("torch", "lightning", "lightning.pytorch") if m in sys.modules))
"""


def best_of(cmd: list[str], repeats: int) -> tuple[float, str]:
    """Shortest wall time of ``repeats`` runs of ``cmd`` and the output of the last one."""
    times, output = [], ""
    for _ in range(repeats):
        start = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        times.append(time.perf_counter() - start)
        output = done.stdout
    return min(times), output


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per measurement (the best is reported)")
    args = parser.parse_args()
    with open("/proc/loadavg") if os.path.exists("/proc/loadavg") else open(os.devnull) as f:
        load = f.read().strip() or "n/a"
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {load}")
    floor, _ = best_of([sys.executable, "-c", "import torch, lightning"], args.repeats)
    print(f"{'import torch, lightning':>26}: {floor:6.2f} s")
    worst = 0.0
    for name, module in COMMANDS.items():
        seconds, _ = best_of([sys.executable, "-m", module, "--help"], args.repeats)
        _, probe = best_of([sys.executable, "-c", PROBE, module], 1)
        heavy = probe.rsplit("HEAVY:", 1)[-1].strip()
        worst = max(worst, seconds)
        print(f"{name + ' --help':>26}: {seconds:6.2f} s  ({seconds / floor:4.2f} x the import; heavy modules "
              f"imported: {heavy})")
    print(f"slowest --help: {worst:.2f} s ({'within' if worst < 3.0 else 'OVER'} the 3 s target)")


if __name__ == "__main__":
    main()
