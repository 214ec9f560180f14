"""The benchmark modules' shared shape: ``tables(quick)`` and ``main(argv)`` in each, one
markdown writer (benchmarks/_common.py). The tables themselves are run by `slowkinks bench`."""

import inspect

import numpy as np
import pandas as pd

from slowkinks import bench


def test_every_benchmark_has_tables_and_main():
    for name in (*bench.BENCHMARKS, "tracking_cell"):
        module = bench._module(name)
        assert list(inspect.signature(module.tables).parameters)[0] == "quick", name
        assert callable(module.main), name


def test_markdown_section_has_command_machine_and_tables():
    common = bench._module("_common")
    frame = pd.DataFrame({"method": ["LSODA", "BDF"], "seconds": [0.123456, np.nan]})
    frame.attrs["problem"] = "beta=0.05"
    frame.attrs["summary"] = "- one line"
    text = common.to_markdown({"cost": frame}, "python -m benchmarks.x", "a machine")
    assert text.splitlines()[:3] == ["Command: `python -m benchmarks.x`", "", "Machine: a machine"]
    assert "### cost\n\nProblem: beta=0.05\n\n| method | seconds |" in text
    assert "| LSODA | 0.1235 |" in text and "| BDF |  |" in text and "- one line" in text


def test_machine_line_names_the_versions():
    line = bench.machine()
    assert "python" in line and "numpy" in line and "opencv" in line and "lmfit" in line
