"""slowkinks.accuracy: a report against the truth of a rendered clip, on hand-made files whose
errors are known exactly."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from slowkinks.accuracy import ACCURACY, COLUMNS, compare, read_truth, summary, truth_tracks_path
from slowkinks.errors import InputError


def _cell_files(tmp_path):
    """A cell report with psi off by +0.1 deg (stderr 0.05: z = 2) and one frame's sign wrong."""
    out = tmp_path / "out"
    out.mkdir()
    frames = np.arange(40)
    truth_psi = np.linspace(20.0, -19.0, 40)  # crosses zero between frames 20 and 21
    psi = truth_psi + 0.1
    psi[5] = -psi[5]  # a sign error where |psi| > 2
    tracks = pd.DataFrame({"frame": frames, "t_s": frames / 10.0, "pair": 1, "psi_deg": psi,
                           "psi_stderr_deg": 0.05})
    tracks.to_csv(out / "tracks.csv", index=False)
    truth_tracks = tracks.assign(psi_deg=truth_psi).drop(columns="psi_stderr_deg")
    truth_tracks.to_csv(tmp_path / "truth_tracks.csv", index=False)
    pd.DataFrame({"pair": [1], "t_snap_s": [2.08], "t_snap_stderr_s": [0.02]}).to_csv(
        out / "events.csv", index=False)
    fit = {"kind": "cell", "truss": {"pair": 1, "beta": {"value": 0.052, "stderr": 0.001},
                                     "tau_s": {"value": 5.9, "stderr": 0.05},
                                     "delta": {"value": 0.001, "stderr": None}},
           "warnings": []}
    (out / "fit.json").write_text(json.dumps(fit))
    truth = {"kind": "cell", "fps": 10.0, "truss": {"beta": 0.05, "tau_s": 6.0, "delta": 0.001},
             "events": [{"pair": 1, "t_snap_s": 2.05}]}
    (tmp_path / "truth.json").write_text(json.dumps(truth))
    return out, tmp_path / "truth.json"


def test_cell_report_against_its_truth(tmp_path):
    out, truth = _cell_files(tmp_path)
    table = compare(out, truth).set_index("quantity")
    assert table.loc["truss beta", "error"] == pytest.approx(0.002)
    assert table.loc["truss beta", "z"] == pytest.approx(2.0)
    assert table.loc["truss tau_s", "z"] == pytest.approx(-2.0)
    assert np.isnan(table.loc["truss delta", "z"])  # no stderr: no z, not a crash
    assert table.loc["t_snap_s pair 1", "z"] == pytest.approx(1.5)
    snaps = table.loc["snap times (all; value = mean lateness in frames)"]
    assert snaps["value"] == pytest.approx(0.3) and snaps["cover95"] == 1.0
    series = table.loc["psi_deg (every frame)"]
    assert series["sign_errors"] == 1 and series["n"] == 40
    assert series["cover95"] == pytest.approx(0.0)  # z = 2 everywhere (and one far off)
    written = pd.read_csv(out / ACCURACY)
    assert written["quantity"].tolist() == table.index.tolist()


def test_truth_files_are_checked(tmp_path):
    out, truth = _cell_files(tmp_path)
    assert truth_tracks_path(truth) == tmp_path / "truth_tracks.csv"
    with pytest.raises(InputError, match="cell clip, but the scene is a strip"):
        read_truth(truth, "strip")
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="bad.json: not a truth file"):
        read_truth(tmp_path / "bad.json")
    with pytest.raises(InputError, match="missing.json: cannot read"):
        read_truth(tmp_path / "missing.json")


def test_summary_gives_a_zero_truth_its_difference_not_a_percentage(tmp_path):
    rows = [{"quantity": "chain beta", "unit": "", "truth": 0.05, "value": 0.051,
             "stderr": 0.001, "error": 0.001, "z": 1.0},
            {"quantity": "chain t_touch_s", "unit": "s", "truth": 0.0, "value": -0.06,
             "stderr": 0.15, "error": -0.06, "z": -0.4}]
    text = summary(pd.DataFrame(rows).reindex(columns=COLUMNS), tmp_path / "truth.json")
    assert "chain beta: 0.051 vs 0.05 (+2.00 %, z +1.0)" in text
    assert "chain t_touch_s: -0.06 vs 0 (-0.06 s, z -0.4)" in text
    assert "nan" not in text
