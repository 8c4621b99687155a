"""Run every ``bench/bench_*.py`` module's ``main()`` in turn (alphabetical order)."""

from __future__ import annotations

import importlib
from pathlib import Path


def main() -> None:
    """Discover the benchmark modules by file name and run each ``main()`` (no arguments)."""
    for path in sorted(Path(__file__).parent.glob("bench_*.py")):
        module = importlib.import_module(f"bench.{path.stem}")
        print(f"== {path.stem} ==", flush=True)
        module.main()


if __name__ == "__main__":
    main()
