"""Regenerate the shipped samples: ``python data_samples/regenerate.py [--quiet]``.

Renders each scene file here with ``slowkinks.render.render`` and leaves, beside the scene, its
clip (the scene's ``video``), ``<stem>_truth.json`` and ``<stem>_truth_tracks.csv``. Fails if a
clip exceeds 3 MB (the samples ship with the repository).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from slowkinks.render import render
from slowkinks.scene import load_scene

HERE = Path(__file__).resolve().parent
SCENES = ("strip12.toml", "cell.toml")
MAX_BYTES = 3_000_000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("scenes", nargs="*", default=SCENES, help="scene files in this folder")
    args = parser.parse_args(argv)
    status = 0
    for name in args.scenes:
        scene = load_scene(HERE / name)
        with tempfile.TemporaryDirectory(dir=HERE) as tmp:
            result = render(scene, tmp, progress=not args.quiet)
            os.replace(result.video, HERE / result.video.name)
            os.replace(result.truth_json, HERE / f"{scene.path.stem}_truth.json")
            os.replace(result.truth_tracks, HERE / f"{scene.path.stem}_truth_tracks.csv")
        size = (HERE / result.video.name).stat().st_size
        print(f"{name}: {result.video.name} {result.n_frames} frames at {result.fps:g} fps, "
              f"{size / 1e6:.2f} MB", *(f"warning: {w}" for w in result.warnings), sep="\n  ")
        if size > MAX_BYTES:
            print(f"  error: {result.video.name} is over {MAX_BYTES / 1e6:g} MB", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
