"""``slowkinks bench``: the speed-against-error tables of the benchmarks, printed and as CSV.

The studies live in the checkout's ``benchmarks/`` folder (not installed with the package);
this module runs their table functions with full or quick sizes, prints each table and writes
it to ``DIR/<benchmark>_<table>.csv``.
"""

from __future__ import annotations

import importlib
import platform
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from slowkinks.errors import InputError
from slowkinks.io import atomic_write

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Table:
    """One table: ``function`` of ``benchmarks/<benchmark>.py`` and its arguments in a full and
    a quick run; ``quick`` None leaves the table out of a quick run (no small size exists)."""

    function: str
    full: dict = field(default_factory=dict)
    quick: dict | None = field(default_factory=dict)


BENCHMARKS = ("models", "tracking", "fitting")
# The table functions of the benchmarks that have no ``tables(quick)`` of their own.
TABLES: dict[str, tuple[Table, ...]] = {
    "fitting": (
        Table("chain_options", quick=None),
        Table("chain_seeds", {"n_seeds": 20}, {"n_seeds": 2}),
        Table("chain_truths", {"n_truths": 50}, {"n_truths": 2}),
        Table("truss_options", {"n_seeds": 5}, {"n_seeds": 2}),
    ),
}


def _module(name: str):
    if not (ROOT / "benchmarks" / f"{name}.py").is_file():
        raise InputError(
            f"{ROOT / 'benchmarks' / (name + '.py')}: not found; `slowkinks bench` runs from a "
            "source checkout of slowkinks (the benchmarks are not installed)"
        )
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return importlib.import_module(f"benchmarks.{name}")


def machine() -> str:
    """One line naming the machine and the versions the timings depend on."""
    import cv2
    import numpy
    import scipy

    return (
        f"{platform.node()} {platform.machine()} ({platform.processor() or 'cpu unknown'}), "
        f"python {platform.python_version()}, numpy {numpy.__version__}, scipy "
        f"{scipy.__version__}, pandas {pd.__version__}, opencv {cv2.__version__}"
    )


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
        for table, frame in _tables(_module(name), name, quick, say):
            key = f"{name}_{table}"
            results[key] = frame
            with atomic_write(out / f"{key}.csv", newline="") as fh:
                frame.to_csv(fh, index=False, float_format="%.6g")
            say(f"\n## {name}.{table} -> {out / (key + '.csv')}\n")
            say(frame.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        say(f"\n({name}: {time.perf_counter() - start:.0f} s)")
    return results


def _tables(module, name: str, quick: bool, say: Callable[[str], None]
            ) -> Iterator[tuple[str, pd.DataFrame]]:
    """(table name, table) of one benchmark: its own ``tables(quick)`` when it has one."""
    if name not in TABLES:
        yield from module.tables(quick=quick).items()
        return
    for table in TABLES[name]:
        kwargs = table.quick if quick else table.full
        if kwargs is None:
            say(f"\n## {name}.{table.function}: left out of a quick run")
            continue
        yield table.function, getattr(module, table.function)(**kwargs)
