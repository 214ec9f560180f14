"""What the benchmark modules share: the machine line, the markdown writer, a timer, the
H.264 writer of the synthetic clips and the command line of ``python -m benchmarks.<name>``.

Every benchmark module has ``tables(quick: bool) -> dict[str, DataFrame]`` and
``main(argv=None)``; ``slowkinks bench`` calls the former, ``python -m benchmarks.<name>`` the
latter, which prints the tables as the markdown section that goes into RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import scipy


def _version(package: str) -> str:
    """The version of one of the packages the timings depend on, or 'not installed'."""
    try:
        if package == "opencv":
            import cv2

            return cv2.__version__
        if package == "ffmpeg":
            import imageio_ffmpeg

            return imageio_ffmpeg.get_ffmpeg_version()
        module = __import__(package)
        return str(module.__version__)
    except ImportError:
        return "not installed"


def machine(packages: Iterable[str] = ()) -> str:
    """One line naming the machine, its load and the versions the timings depend on (numpy,
    scipy, pandas always; ``packages`` among opencv, ffmpeg, trackpy, lmfit or any module with
    a ``__version__``)."""
    cpu = platform.processor() or "cpu unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if "model name" in line)
    except (OSError, StopIteration):
        pass
    load = f", load {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    extra = "".join(f", {name} {_version(name)}" for name in packages)
    return (f"{platform.node()} {platform.machine()} ({cpu}, {os.cpu_count()} cores{load}), "
            f"python {platform.python_version()}, numpy {np.__version__}, scipy "
            f"{scipy.__version__}, pandas {pd.__version__}{extra}, "
            f"OPENBLAS_NUM_THREADS={threads}")


def timed(fn: Callable[[], object], repeat: int = 1) -> tuple[float, object]:
    """(best wall time of ``repeat`` runs, result of the last run)."""
    best, out = np.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def markdown_table(frame: pd.DataFrame) -> str:
    """A DataFrame as a markdown table (floats to 4 significant digits, NaN left empty)."""
    def fmt(v):
        if isinstance(v, float | np.floating):
            return "" if np.isnan(v) else f"{v:.4g}"
        return str(v)

    head = "| " + " | ".join(map(str, frame.columns)) + " |"
    rule = "| " + " | ".join("---" for _ in frame.columns) + " |"
    body = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in frame.itertuples(False)]
    return "\n".join([head, rule, *body])


def to_markdown(frames: dict[str, pd.DataFrame], command: str, machine_line: str) -> str:
    """The tables as one markdown section of RESULTS.md: the command and machine, then per
    table a heading, its ``attrs["problem"]`` line, the table and its ``attrs["summary"]``."""
    lines = [f"Command: `{command}`", "", f"Machine: {machine_line}", ""]
    for name, frame in frames.items():
        lines += [f"### {name}", ""]
        if "problem" in frame.attrs:
            lines += [f"Problem: {frame.attrs['problem']}", ""]
        lines += [markdown_table(frame), ""]
        if "summary" in frame.attrs:
            lines += [frame.attrs["summary"], ""]
    return "\n".join(lines)


def write_h264(frames: np.ndarray, path: Path, *, crf: int = 18, fps: float = 30.0,
               preset: str = "fast", extra: Sequence[str] = ()) -> Path:
    """Grey frames (n, h, w) as a libx264 file (yuv420p) at ``path``; ``extra``: more ffmpeg
    output options (``["-g", "10"]``: a keyframe every 10 frames)."""
    import imageio_ffmpeg

    h, w = frames.shape[1:]
    gen = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, codec="libx264",
                                      pix_fmt_in="gray", pix_fmt_out="yuv420p", quality=None,
                                      macro_block_size=1, ffmpeg_log_level="error",
                                      output_params=["-crf", str(crf), "-preset", preset,
                                                     *extra])
    gen.send(None)
    for f in frames:
        gen.send(np.ascontiguousarray(f))
    gen.close()
    return path


def main(
    argv: Sequence[str] | None,
    *,
    name: str,
    doc: str,
    tables: Callable[..., dict[str, pd.DataFrame]],
    packages: Iterable[str] = (),
    configure: Callable[[argparse.ArgumentParser], None] | None = None,
    options: Callable[[argparse.Namespace], dict] | None = None,
) -> int:
    """``python -m benchmarks.<name> [--quick] ...``: run ``tables(quick, **options(args))`` and
    print them with :func:`to_markdown`. ``configure`` adds a module's own arguments."""
    parser = argparse.ArgumentParser(prog=f"python -m benchmarks.{name}",
                                     description=doc.strip().split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="small sizes, one repeat: a smoke run of every table")
    if configure is not None:
        configure(parser)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    frames = tables(quick=args.quick, **(options(args) if options else {}))
    command = " ".join([f"python -m benchmarks.{name}", *argv])
    print(to_markdown(frames, command, machine(packages)))
    return 0
