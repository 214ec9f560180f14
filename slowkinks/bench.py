"""``slowkinks bench``: the speed-against-error tables of the benchmarks, printed and as CSV.

The studies live in the checkout's ``benchmarks/`` folder (not installed with the package);
this module runs their table functions with full or quick sizes, prints each table and writes
it to ``DIR/<benchmark>_<table>.csv``.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from slowkinks.errors import InputError
from slowkinks.io import atomic_write

if TYPE_CHECKING:
    import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ("models", "tracking", "fitting", "compression")
# For ``slowkinks bench --help`` (cheap to import: pandas is loaded only by the benchmarks).
WHERE = ("Runs only from a source checkout of slowkinks: the benchmarks live in its benchmarks/ "
         "folder, which is not installed with the package; elsewhere it stops with one error "
         "line and exit status 2.")


def _module(name: str):
    """The benchmark module ``benchmarks.<name>`` of the checkout (InputError outside one)."""
    return _load(name)


def _load(name: str):
    if not (ROOT / "benchmarks" / f"{name}.py").is_file():
        raise InputError(
            f"{ROOT / 'benchmarks' / (name + '.py')}: not found; `slowkinks bench` runs from a "
            "source checkout of slowkinks (the benchmarks are not installed with the package)"
        )
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module(f"benchmarks.{name}")


def machine() -> str:
    """One line naming the machine and the versions the timings depend on."""
    return _load("_common").machine(("opencv", "ffmpeg", "trackpy", "lmfit"))


def run_benchmarks(
    out: Path,
    *,
    quick: bool = False,
    only: Sequence[str] | None = None,
    echo: Callable[[str], None] | None = print,
) -> dict[str, pd.DataFrame]:
    """Run the tables of ``only`` (default every benchmark); returns them by
    ``<benchmark>_<table>`` and writes each as CSV into ``out``."""
    say = echo or (lambda text: None)
    say(f"# slowkinks bench{' --quick' if quick else ''}: {machine()}")
    results: dict[str, pd.DataFrame] = {}
    for name in only or BENCHMARKS:
        start = time.perf_counter()
        for table, frame in _module(name).tables(quick=quick).items():
            key = f"{name}_{table}"
            results[key] = frame
            with atomic_write(out / f"{key}.csv", newline="") as fh:
                frame.to_csv(fh, index=False, float_format="%.6g")
            say(f"\n## {name}.{table} -> {out / (key + '.csv')}\n")
            say(frame.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        say(f"\n({name}: {time.perf_counter() - start:.0f} s)")
    return results
