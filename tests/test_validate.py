"""``python -m neckjax validate nbdl``: refusals (fast) and a whole run on one volunteer (slow)."""

import numpy as np
import pandas as pd
import pytest
from conftest import REPO

from neckjax.cli.commands import main
from neckjax.study.validate import HEAD_CHANNELS, T1_FILTER_HZ, lowpass, score_channel

SUBJECT = REPO / "data" / "nbdl-15g-frontal" / "subjects" / "PID1636.csv"


def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    d = pd.read_csv(SUBJECT).drop(columns=["head_z_disp_mm"])
    bad = tmp_path / "bad.csv"
    d.to_csv(bad, index=False)
    out = tmp_path / "out"
    assert main(["validate", "nbdl", str(SUBJECT), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing column(s) head_z_disp_mm" in err[0]
    assert not out.exists()


def test_score_of_identical_and_shifted_curves():
    """ISO/TS 18571 through the package: a curve against itself rates 1; a copy 20 % too large
    loses magnitude and corridor points but keeps its phase."""
    t = np.arange(0, 200.5, 0.5)
    x = np.sin(np.pi * t / 200) ** 2 * 80
    same = score_channel(t, x, x)
    assert all(v == pytest.approx(1.0) for v in same.values())
    big = score_channel(t, x, 1.2 * x)
    assert big["phase"] == pytest.approx(1.0) and big["magnitude"] < 1 and big["corridor"] < 1


@pytest.mark.slow
def test_validate_one_volunteer(tmp_path):
    out = tmp_path / "out"
    assert main(["validate", "nbdl", str(SUBJECT), "--out", str(out), "--quiet"]) == 0
    data = pd.read_csv(SUBJECT)
    head = pd.read_csv(out / "PID1636" / "head.csv")
    assert list(head.columns) == ["time_ms", *HEAD_CHANNELS]
    assert np.array_equal(head.time_ms, data.time_ms)
    # at t = 0 the head is at rest on the torso (q = 0): no displacement, and the rotation of the
    # T1 drive's first sample, which the low-pass filter moves off the data's 0 (-1.2e-9 deg here)
    t1_start = lowpass(data.t1_y_rot_deg.to_numpy(), 0.5e-3, T1_FILTER_HZ)[0]
    assert head.head_x_disp_mm[0] == 0 and abs(head.head_y_rot_deg[0] - t1_start) < 1e-15
    scores = pd.read_csv(out / "scores.csv")
    assert set(scores.channel) == set(HEAD_CHANNELS) and len(scores) == 6
    assert scores[["corridor", "phase", "magnitude", "slope", "overall"]].apply(lambda c: c.between(0, 1)).all().all()
    assert (out / "nbdl.png").stat().st_size > 10_000
    # the head flexes (positive Y rotation) with the sled deceleration, as the volunteer does
    assert head.head_y_rot_deg.max() > 40
