"""The command line in-process: parsing, help, exit statuses, error lines (no video needed)."""

from __future__ import annotations

import textwrap

import pytest

from slowkinks import cli, pipeline
from slowkinks.cli import main

COMMANDS = ("analyze", "track", "events", "fit", "render", "demo", "bench", "calibrate")

STRIP_SCENE = """\
kind = "strip"
[strip]
cells = 12
pitch_mm = 13.0
"""


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "strip.toml"
    path.write_text(STRIP_SCENE)
    return path


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("slowkinks: error: ")
    return err[0]


def test_every_command_has_help_with_an_example(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    top = capsys.readouterr().out
    for name in COMMANDS:
        assert name in top
        with pytest.raises(SystemExit) as stop:
            main([name, "--help"])
        assert stop.value.code == 0
        text = capsys.readouterr().out
        assert "example:" in text and f"slowkinks {name}" in text.split("example:")[1]
        assert "--quiet" in text


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    assert "COMMAND" in capsys.readouterr().out


def test_bad_usage_is_exit_2(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["analyze", "clip.mp4"])  # --scene and --out missing
    assert stop.value.code == 2
    assert "--scene" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_before_or_after_the_command(where, scene, tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_analyze(video, scene_, out, *, progress):
        seen.update(video=video, kind=scene_.kind, out=out, progress=progress)
        return {"kind": "strip", "warnings": []}

    monkeypatch.setattr(pipeline, "analyze", fake_analyze)
    argv = ["analyze", "clip.mp4", "--scene", str(scene), "--out", str(tmp_path / "o")]
    argv = ["--quiet", *argv] if where == "before" else [*argv, "-q"]
    assert main(argv) == 0
    assert seen == {"video": "clip.mp4", "kind": "strip", "out": tmp_path / "o",
                    "progress": False}
    assert capsys.readouterr().out == ""


def test_summary_printed_without_quiet(scene, tmp_path, monkeypatch, capsys):
    report = {
        "kind": "strip",
        "kink": {"speed_mm_s": {"value": 12.5, "stderr": 0.1}, "direction": 1,
                 "origin_cell": 1, "onset_s": {"value": 3.0, "stderr": None}},
        "chain": {"beta": {"value": 0.05, "stderr": 0.001}, "L": {"value": 1.0, "stderr": 0.01},
                  "tau_s": {"value": 6.0, "stderr": 0.05}, "h": {"value": 3.0, "stderr": 0.1},
                  "touched_cell": 1, "t_touch_s": {"value": 2.5, "stderr": 0.06}},
        "warnings": ["kink.onset_s: stderr could not be estimated"],
    }
    monkeypatch.setattr(pipeline, "analyze", lambda *a, **k: report)
    assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    # stderr to two significant digits, the value to the same decimals
    assert "kink speed 12.50 +- 0.10 mm/s towards higher cells, from cell 1 at 3 s" in out
    assert "beta 0.0500 +- 0.0010" in out and "L 1.000 +- 0.010" in out
    assert "tau 6.000 +- 0.050 s" in out
    assert "touched cell 1 at 2.500 +- 0.060 s" in out
    assert "warning: kink.onset_s: stderr could not be estimated" in out
    del report["chain"]["t_touch_s"]  # a report from before the touch time was fitted
    assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(tmp_path)]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("chain:"))
    assert line.endswith("touched cell 1"), line


@pytest.mark.parametrize(
    ("raised", "status"),
    [(RuntimeError("boom"), 1), (ValueError("a plain ValueError is a bug"), 1),
     (KeyboardInterrupt(), 130)],
)
def test_bugs_and_interrupts(raised, status, scene, tmp_path, monkeypatch, capsys):
    def fake_analyze(*args, **kwargs):
        raise raised

    monkeypatch.setattr(pipeline, "analyze", fake_analyze)
    assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(tmp_path)]) == status
    err = capsys.readouterr().err
    if status == 1:
        assert "Traceback" in err and "internal error" in err
    else:
        assert "interrupted" in err


def test_ctrl_c_while_the_libraries_load_is_an_interrupt(scene, tmp_path, monkeypatch,
                                                        capsys):
    """The libraries' error types were imported before the command's try: their imports
    (scipy, pandas) take seconds on a busy machine, and a Ctrl-C in those seconds ended in a
    traceback and a kill by SIGINT (7 of 7 signals 2 to 6 s into `analyze`). Now nothing is
    imported outside it; a Ctrl-C inside an import is an interrupt like any other."""
    def interrupted_import():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_input_errors", interrupted_import)
    monkeypatch.setattr(pipeline, "analyze", lambda *a, **k: {})
    monkeypatch.setattr(pipeline, "summary", lambda *a, **k: "")
    assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(tmp_path)]) == 0
    monkeypatch.setattr(pipeline, "analyze", lambda *a, **k: interrupted_import())
    assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(tmp_path)]) == 130
    assert "interrupted" in capsys.readouterr().err


def test_library_input_errors_are_exit_2(scene, tmp_path, monkeypatch, capsys):
    """Each listed library error is bad input: one line, even if the library wrote two."""
    for error in cli._input_errors():
        def fake_analyze(*args, error=error, **kwargs):
            raise error("clip.mp4: frame 17:\nno dots found")

        monkeypatch.setattr(pipeline, "analyze", fake_analyze)
        assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(tmp_path)]) == 2
        assert _one_error_line(capsys).endswith("clip.mp4: frame 17: no dots found")


def test_scene_with_an_unknown_key_is_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(STRIP_SCENE + "colour = 3\n")
    out = tmp_path / "out"
    assert main(["analyze", "clip.mp4", "--scene", str(bad), "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "bad.toml" in line and "colour" in line
    assert not out.exists()


def test_scene_saved_by_windows_editors(tmp_path, capsys):
    """A byte-order mark (Notepad's UTF-8 before 2019) read as "invalid TOML at line 1,
    column 1"; a Windows-1252 comment ("Müller") was a traceback, exit 1."""
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + STRIP_SCENE.encode())
    assert main(["events", str(tmp_path), "--scene", str(bom)]) == 2
    assert "tracks.csv" in _one_error_line(capsys)  # read: the stage's own input is missing
    latin = tmp_path / "latin.toml"
    latin.write_bytes(("# Messung Müller\n" + STRIP_SCENE).encode("cp1252"))
    assert main(["events", str(tmp_path), "--scene", str(latin)]) == 2
    line = _one_error_line(capsys)
    assert "latin.toml" in line and "not UTF-8" in line


def test_missing_video_is_exit_2(scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["track", str(tmp_path / "nope.mp4"), "--scene", str(scene),
                 "--out", str(out)]) == 2
    assert "nope.mp4" in _one_error_line(capsys)
    assert not (out / "tracks.csv").exists()


def test_no_video_anywhere_is_exit_2(scene, tmp_path, capsys):
    assert main(["analyze", "--scene", str(scene), "--out", str(tmp_path)]) == 2
    assert "strip.toml" in _one_error_line(capsys)


def test_stage_without_its_input_is_exit_2(scene, tmp_path, capsys):
    assert main(["events", str(tmp_path), "--scene", str(scene)]) == 2
    line = _one_error_line(capsys)
    assert "tracks.csv" in line and "slowkinks track" in line
    assert main(["fit", str(tmp_path), "--scene", str(scene)]) == 2
    assert "tracks.csv" in _one_error_line(capsys)


def test_tracks_saved_by_a_spreadsheet_with_decimal_commas_is_exit_2(scene, tmp_path, capsys):
    """tracks.csv opened and saved by a spreadsheet set to decimal commas: ';' between the
    fields. It read as "column 'frame' missing (... a scene of another kind?)"."""
    (tmp_path / "tracks.csv").write_text("frame;t_s;cell;strain\n0;0;1;0\n1;0,1;1;0,001\n")
    assert main(["events", str(tmp_path), "--scene", str(scene)]) == 2
    line = _one_error_line(capsys)
    assert "tracks.csv" in line and "';'" in line and "another kind" not in line


def test_truth_of_the_wrong_kind_is_exit_2_before_any_work(scene, tmp_path, capsys):
    (tmp_path / "truth.json").write_text('{"kind": "cell"}')
    out = tmp_path / "out"
    assert main(["analyze", str(tmp_path / "clip.mp4"), "--scene", str(scene), "--out",
                 str(out), "--truth", str(tmp_path / "truth.json")]) == 2
    assert "truth.json: the truth of a cell clip" in _one_error_line(capsys)
    assert not out.exists()


def test_tracks_of_the_wrong_kind_is_exit_2(scene, tmp_path, capsys):
    (tmp_path / "tracks.csv").write_text(textwrap.dedent("""\
        frame,t_s,pair,psi_deg
        0,0.0,1,12.0
        """))
    assert main(["events", str(tmp_path), "--scene", str(scene)]) == 2
    assert "'cell' missing" in _one_error_line(capsys)


def test_bench_prints_and_writes_each_table(tmp_path, monkeypatch, capsys):
    import types

    import pandas as pd

    from slowkinks import bench

    table = pd.DataFrame({"method": ["LSODA", "BDF"], "seconds": [0.5, 2.0]})
    calls = []

    def fake_module(name):
        def tables(quick):
            calls.append((name, quick))
            return {"cost": table}
        return types.SimpleNamespace(tables=tables)

    monkeypatch.setattr(bench, "_module", fake_module)
    assert main(["bench", "--quick", "--only", "models", "--out", str(tmp_path)]) == 0
    assert calls == [("models", True)]
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "models_cost.csv"), table)
    out = capsys.readouterr().out
    assert "models.cost" in out and "LSODA" in out and "python" in out


def test_bench_outside_a_checkout_is_exit_2(tmp_path, monkeypatch, capsys):
    from slowkinks import bench

    monkeypatch.setattr(bench, "ROOT", tmp_path)
    assert main(["bench", "--only", "fitting", "--out", str(tmp_path / "b")]) == 2
    assert "source checkout" in _one_error_line(capsys)


def test_images_without_a_clock_is_exit_2(scene, tmp_path, capsys):
    import cv2
    import numpy as np

    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), np.full((40, 60), 200, np.uint8))
    out = tmp_path / "out"
    assert main(["track", str(folder), "--scene", str(scene), "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "frames" in line and "`fps`" in line
    assert not out.exists()


def test_render_writes_clip_and_truth(tmp_path, capsys):
    scene = tmp_path / "tiny.toml"
    scene.write_text(STRIP_SCENE.replace("cells = 12", "cells = 4") + textwrap.dedent("""\
        [simulate]
        width = 320
        height = 120
        fps = 10.0
        duration_s = 2.0
        """))
    out = tmp_path / "render"
    assert main(["render", str(scene), "--out", str(out), "--seed", "1", "--codec", "mjpg"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["tiny.avi", "truth.json", "truth_tracks.csv"]
    import json

    n_frames = json.loads((out / "truth.json").read_text())["n_frames"]
    assert n_frames in (20, 21)  # 2 s at 10 fps, with or without the end point
    captured = capsys.readouterr()
    assert f"rendered {n_frames} frames at 10 fps (mjpg)" in captured.out
    assert "no cell snapped" in captured.err  # the renderer's warnings reach the user


def test_output_folder_that_is_a_file_is_exit_2(tmp_path, monkeypatch, capsys):
    import types

    import pandas as pd

    from slowkinks import bench

    monkeypatch.setattr(bench, "_module", lambda name: types.SimpleNamespace(
        tables=lambda quick: {"cost": pd.DataFrame({"a": [1]})}))
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    assert main(["bench", "--only", "models", "--out", str(blocked / "sub"), "-q"]) == 2
    assert "a_file" in _one_error_line(capsys)


def test_a_read_only_output_folder_is_exit_2_before_any_work(scene, tmp_path, monkeypatch,
                                                              capsys):
    """A read-only --out (a shared results disk) was found only when the first file was
    written, after the whole tracking, and the error named a hidden temporary file
    ('.tracks.k2j4.tmp.csv'). Now the folder is tried first and named. (The tests run as
    root, for whom no folder is read-only: the denial is the file system's, simulated.)"""
    import tempfile
    from pathlib import Path

    from slowkinks import io

    readonly = tmp_path / "results"
    readonly.mkdir()

    def denied(*args, dir=None, **kwargs):
        raise PermissionError(13, "Permission denied", str(Path(dir) / ".tracks.k2j4.tmp.csv"))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    monkeypatch.setattr(pipeline, "analyze", lambda *a, **k: pytest.fail("work was done"))
    for out in (readonly, readonly / "clip 1"):
        assert main(["analyze", "x.mp4", "--scene", str(scene), "--out", str(out)]) == 2
        line = _one_error_line(capsys)
        assert line.endswith(f"Permission denied (on the output path): '{readonly}'"), line
    assert not (readonly / "clip 1").exists()
    with pytest.raises(PermissionError) as info, io.atomic_write(readonly / "fit.json"):
        pass
    assert str(info.value).endswith(f"'{readonly / 'fit.json'}'")
