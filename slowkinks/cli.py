"""The ``slowkinks`` command line.

Each subcommand lives in a small ``_cmd_*`` function. Exit status (DESIGN section 5): 0 done;
2 bad input (``InputError`` or one of the library input errors listed in ``_input_errors``),
with one line on stderr; 1 a bug (traceback on stderr); 130 interrupted. Heavy modules are
imported inside the commands so that ``--help`` answers at once.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import textwrap
import traceback
from pathlib import Path

from slowkinks import __version__
from slowkinks.bench import BENCHMARKS
from slowkinks.bench import WHERE as BENCH_WHERE
from slowkinks.errors import InputError
from slowkinks.io import writable_folder
from slowkinks.scene import CODECS

log = logging.getLogger("slowkinks")

EXIT_OK, EXIT_BUG, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _input_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that mean bad input, never a blanket ``ValueError``.

    ``SceneError`` is an ``InputError``; then the libraries' own ``ValueError`` subclasses for
    a missing or unreadable video, markers not found, dots miscounted; then the file-system
    errors of an output path the user gave that cannot be written (their message names it).
    """
    from tracking.aruco import MarkerError
    from tracking.dots import DotError
    from tracking.frames import FrameSourceError

    return (InputError, FrameSourceError, MarkerError, DotError,
            PermissionError, FileExistsError, NotADirectoryError, IsADirectoryError)


def _progress(args: argparse.Namespace) -> bool:
    """Progress bars only for a person watching: not with --quiet, not into a pipe or log."""
    return not args.quiet and sys.stderr.isatty()


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(text, flush=True)


def _load_scene(path: str):
    from slowkinks.scene import load_scene

    return load_scene(path)


def _truth(args: argparse.Namespace, kind: str) -> Path | None:
    """The --truth file, checked against the scene's kind before any work is done (None when
    not given)."""
    from slowkinks.accuracy import read_truth

    if getattr(args, "truth", None) is None:
        return None
    read_truth(args.truth, kind)
    return Path(args.truth)


def _against_truth(args: argparse.Namespace, out: Path, truth: Path | None) -> None:
    if truth is not None:
        from slowkinks import accuracy

        _say(args, accuracy.summary(accuracy.compare(out, truth), truth)
             + f"\n(table: {out / accuracy.ACCURACY})")


def _cmd_analyze(args: argparse.Namespace) -> int:
    from slowkinks import pipeline

    scene = _load_scene(args.scene)
    truth = _truth(args, scene.kind)
    report = pipeline.analyze(args.video, scene, writable_folder(args.out),
                              progress=_progress(args))
    _say(args, pipeline.summary(report, Path(args.out)))
    _against_truth(args, Path(args.out), truth)
    return EXIT_OK


def _cmd_track(args: argparse.Namespace) -> int:
    from slowkinks import pipeline

    scene = _load_scene(args.scene)
    path = pipeline.track(args.video, scene, writable_folder(args.out),
                          progress=_progress(args))
    _say(args, f"wrote {path}")
    return EXIT_OK


def _cmd_events(args: argparse.Namespace) -> int:
    from slowkinks import pipeline

    scene = _load_scene(args.scene)
    path = pipeline.events(Path(args.dir), scene)
    _say(args, f"wrote {path}")
    return EXIT_OK


def _cmd_fit(args: argparse.Namespace) -> int:
    from slowkinks import pipeline

    scene = _load_scene(args.scene)
    truth = _truth(args, scene.kind)
    report = pipeline.fit(Path(args.dir), scene, progress=_progress(args))
    _say(args, pipeline.summary(report, Path(args.dir)))
    _against_truth(args, Path(args.dir), truth)
    return EXIT_OK


def _cmd_render(args: argparse.Namespace) -> int:
    from slowkinks.render import render

    scene = _load_scene(args.scene)
    result = render(scene, writable_folder(args.out), seed=args.seed,
                    progress=_progress(args), codec=args.codec)
    _say(args, f"rendered {result.n_frames} frames at {result.fps:g} fps ({result.codec}): "
               f"{result.video}\ntruth: {result.truth_json}, {result.truth_tracks}")
    for warning in result.warnings:
        log.warning("%s", warning)
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from slowkinks import pipeline

    scene_path = pipeline.demo_scene_path()
    scene = _load_scene(str(scene_path))
    out = writable_folder(args.out)
    truth = pipeline.demo_truth_path()
    report = pipeline.analyze(None, scene, out, progress=_progress(args))
    _say(args, pipeline.summary(report, out))
    _against_truth(args, out, truth)
    _say(args, f"demo input: {scene_path}\nreport: {out.resolve()}")
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace) -> int:
    from slowkinks.bench import run_benchmarks

    run_benchmarks(
        Path(args.out),
        quick=args.quick,
        only=args.only,
        echo=None if args.quiet else print,
    )
    return EXIT_OK


def _board_squares(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if not (sep and cols.isdigit() and rows.isdigit()):
        raise InputError(f"--board {text}: expected COLSxROWS squares, e.g. 7x5")
    return int(cols), int(rows)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from slowkinks.calibrate import BoardSpec, calibrate_charuco, read_views
    from slowkinks.io import atomic_write

    spec = BoardSpec(
        _board_squares(args.board),
        args.square_mm,
        args.marker_mm,
        dictionary=args.dictionary,
        legacy=args.legacy,
    )
    spec.board()  # fail on an impossible board before reading any video
    views = read_views(args.sources, max_views=args.max_views, progress=_progress(args))
    cal = calibrate_charuco(views, spec, source=", ".join(args.sources), fix_k3=not args.k3)
    text = cal.to_toml()
    if args.out:
        with atomic_write(args.out) as fh:
            fh.write(text)
    print(text, end="")
    return EXIT_OK


_EXAMPLES = {
    "analyze": "slowkinks analyze clip.mp4 --scene strip12.toml --out results/clip",
    "track": "slowkinks track clip.mp4 --scene strip12.toml --out results/clip",
    "events": "slowkinks events results/clip --scene strip12.toml",
    "fit": "slowkinks fit results/clip --scene strip12.toml",
    "render": "slowkinks render planned.toml --out synthetic/ --seed 3",
    "demo": "slowkinks demo            # report in ./slowkinks-demo/",
    "bench": "slowkinks bench --quick --out bench-results/",
    "calibrate": "slowkinks calibrate board.mp4 --board 7x5 --square-mm 30 --marker-mm 22 \\\n"
    "      --dictionary DICT_5X5_100 >> scene.toml",
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser: one subcommand per stage, each with an example in its --help."""
    common = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: a subcommand's own default must not overwrite the value given before it
    common.add_argument(
        "-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
        help="no progress bars, no summary; errors only",
    )
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS,
        help="more detail on stderr (-vv for debug)",
    )
    parser = argparse.ArgumentParser(
        prog="slowkinks",
        description=textwrap.fill(
            "Test-bench videos of viscoelastic kirigami to panel angles, strains, snap events, "
            "kink speeds and fitted truss/chain models.", 88),
        epilog="examples:\n" + "\n".join(f"  {e}" for e in _EXAMPLES.values())
        + "\n\nexit status: 0 done, 2 bad input (one line on stderr), 1 a bug, 130 interrupted",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"slowkinks {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bars, no summary; errors only")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more detail on stderr (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def command(name: str, help_: str, description: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name,
            help=help_,
            description=textwrap.fill(description, 88),
            epilog=f"example:\n  {_EXAMPLES[name]}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
            parents=[common],
        )

    # the stages: analyze and track read a video, events and fit a folder of earlier outputs
    stages = (
        ("analyze", _cmd_analyze, "video", "track, detect snaps and fit: video to report",
         "Track the video, detect the snaps and fit the models, writing tracks.csv, events.csv, "
         "fit.json and the plots into DIR, then print a summary."),
        ("track", _cmd_track, "video", "stage 1: video to DIR/tracks.csv",
         "Track the video into DIR/tracks.csv."),
        ("events", _cmd_events, "tracks.csv", "stage 2: DIR/tracks.csv to DIR/events.csv",
         "Detect the snap of each cell or pair in DIR/tracks.csv; write DIR/events.csv."),
        ("fit", _cmd_fit, "tracks.csv and events.csv",
         "stage 3: DIR/tracks.csv + events.csv to fit.json and plots",
         "Fit the kink and the chain (strip) or the truss (cell); write DIR/fit.json and the "
         "plots, then print a summary."),
    )
    for name, func, reads, help_, description in stages:
        p = command(name, help_, description)
        if reads == "video":
            p.add_argument("video", nargs="?", metavar="VIDEO",
                           help="the video (a file or a folder of images); default: the "
                           "scene's `video`")
            p.add_argument("--out", required=True, metavar="DIR", help="output folder")
        else:
            p.add_argument("dir", metavar="DIR", help=f"folder holding {reads}")
        p.add_argument("--scene", required=True, help="the scene file (TOML) describing the video")
        if name in ("analyze", "fit"):
            p.add_argument("--truth", metavar="TRUTH_JSON",
                           help="truth.json of a rendered clip (slowkinks render): also write "
                           "DIR/accuracy.csv, each quantity against the truth, and summarise it")
        p.set_defaults(func=func)

    p = command(
        "render",
        "render a synthetic clip of a scene with its ground truth",
        "Render the clip a scene's [simulate] section describes, with truth.json and "
        "truth_tracks.csv, into DIR.",
    )
    p.add_argument("scene", metavar="SCENE", help="the scene file (TOML) with a [simulate] part")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, help="seed of the noise and texture "
                   "(default: the scene's simulate.seed)")
    p.add_argument("--codec", choices=CODECS, help="video codec (default: the scene's "
                   "simulate.codec)")
    p.set_defaults(func=_cmd_render)

    p = command(
        "demo",
        "analyze the shipped 12-cell strip clip",
        "Run analyze on the 12-cell strip clip shipped with slowkinks and say where the report is.",
    )
    p.add_argument("--out", default="slowkinks-demo", metavar="DIR",
                   help="output folder (default ./slowkinks-demo)")
    p.set_defaults(func=_cmd_demo)

    p = command(
        "bench",
        "speed-against-error tables of the models, tracking and fitting",
        "Run the models, tracking, fitting and codec-lag (compression) benchmarks; print their "
        "tables and write them as "
        "CSV into DIR. " + BENCH_WHERE,
    )
    p.add_argument("--out", default="bench-results", metavar="DIR",
                   help="folder for the CSV tables (default ./bench-results)")
    p.add_argument("--quick", action="store_true", help="small sizes: a minute or two")
    p.add_argument("--only", action="append", choices=BENCHMARKS,
                   help="run only this benchmark (repeatable)")
    p.set_defaults(func=_cmd_bench)

    p = command(
        "calibrate",
        "camera intrinsics from a ChArUco board, as a [camera] section",
        "Detect a ChArUco board in images or a video, calibrate the camera and print the "
        "[camera] section to paste into a scene. Film the board from many angles, filling "
        "the frame, at the focus and zoom of the experiment.",
    )
    p.add_argument("sources", nargs="+", metavar="IMAGES_OR_VIDEO",
                   help="image files, folders of images or videos of the board")
    p.add_argument("--board", required=True, metavar="COLSxROWS",
                   help="number of chessboard squares, e.g. 7x5")
    p.add_argument("--square-mm", type=float, required=True, help="side of a square (mm)")
    p.add_argument("--marker-mm", type=float, required=True, help="side of a marker (mm)")
    p.add_argument("--dictionary", default="DICT_5X5_100",
                   help="OpenCV ArUco dictionary (default DICT_5X5_100)")
    p.add_argument("--legacy", action="store_true",
                   help="boards from OpenCV < 4.6 or calib.io with an even number of rows")
    p.add_argument("--k3", action="store_true",
                   help="also fit the third radial term (wide-angle lenses)")
    p.add_argument("--max-views", type=int, default=40,
                   help="use at most this many frames, evenly spread (default 40)")
    p.add_argument("--out", metavar="FILE", help="also write the section to FILE")
    p.set_defaults(func=_cmd_calibrate)
    return parser


def _configure_logging(verbose: int, quiet: bool) -> None:
    levels = {0: logging.WARNING, 1: logging.INFO}
    level = logging.WARNING if quiet else levels.get(verbose, logging.DEBUG)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("slowkinks: %(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 1, 2 or 130)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EXIT_OK
    _configure_logging(args.verbose, args.quiet)
    if args.verbose < 2:
        # FFmpeg and OpenCV print their own lines for a damaged video ("moov atom not found",
        # a backend warning) before our one-line error; they are read when cv2 first loads.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    try:
        return int(args.func(args) or EXIT_OK)
    except KeyboardInterrupt:
        print("slowkinks: interrupted; no partial output was left behind", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        # (the libraries' errors are imported only now: their imports take seconds on a busy
        # machine, and a Ctrl-C there, before the try, ended in a traceback)
        if isinstance(exc, _input_errors()):
            message = " ".join(str(exc).split())  # one line, whatever the library wrote
            print(f"slowkinks: error: {message}", file=sys.stderr)
            return EXIT_INPUT
        traceback.print_exc()
        print(f"slowkinks: internal error (a bug, please report it): {exc!r}", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":
    sys.exit(main())
