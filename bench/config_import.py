"""What validating the config costs a command's start: the import time of the validation libraries usfnav
could use (pydantic, msgspec, cattrs; those installed), of common.training.config (pydantic, the TrainConfig
schema built), and of torch, which every training or evaluation command imports anyway. Each import figure
is the median over fresh interpreters, run in turn in one process so that the machine's load is shared
alike. Then the time to build and validate one config, in this process.

    python3 bench/config_import.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
CANDIDATES = {
    "python alone": "pass",
    "pydantic": "import pydantic, pydantic.dataclasses",
    "msgspec": "import msgspec",
    "cattrs": "import cattrs",
    "common.training.config (pydantic, schema built)": "import common.training.config",
    "torch": "import torch",
    "torch and pydantic": "import torch, pydantic, pydantic.dataclasses",
}
MODULES = {"pydantic": "pydantic", "msgspec": "msgspec", "cattrs": "cattrs"}


def seconds(statement: str) -> float:
    """Wall time of one fresh interpreter that runs `statement`."""
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", statement], check=True, cwd=REPOSITORY)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15, help="fresh interpreters per candidate")
    args = parser.parse_args()
    names = [n for n in CANDIDATES if n not in MODULES or importlib.util.find_spec(MODULES[n]) is not None]
    times: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(args.repeats):  # interleaved, so that a burst of load falls on every candidate alike
        for name in names:
            times[name].append(seconds(CANDIDATES[name]))
    base = statistics.median(times["python alone"])
    print("| import | median ms | above python alone, ms |")
    print("|---|---:|---:|")
    for name in names:
        median = statistics.median(times[name])
        print(f"| {name} | {median * 1000:.0f} | {(median - base) * 1000:.0f} |")
    sys.path.insert(0, str(REPOSITORY))
    from common.training.config import load_config, parse_overrides

    overrides = parse_overrides(["lr=0.001", "workers=2", "gamma=0.95", "agent=sfdp"])
    started, count = time.perf_counter(), 2000
    for _ in range(count):
        load_config(None, overrides)
    print(f"\nvalidating one config with four --set values: {(time.perf_counter() - started) / count * 1e6:.0f} us")


if __name__ == "__main__":
    main()
