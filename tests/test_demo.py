"""The demo job end to end: real solves, real files."""

import json

import pytest

from jobs import demo


def test_demo_writes_a_consistent_report(tmp_path):
    assert demo.main(["--out", str(tmp_path), "--no-plot"]) == 0
    report = json.loads((tmp_path / "nominal_hop.json").read_text())
    paper, *consistent = (v for k, v in report.items() if k != "flight")
    # The paper's conditions step the leg force by m·g·cos γ at touchdown; ours do not.
    assert paper["leg_force_at_ends_N"][0] == pytest.approx(9.81 * 0.99604, rel=1e-3)
    for row in consistent:
        assert row["status"] == "CONVERGED" and row["feasible"]
        assert max(abs(f) for f in row["leg_force_at_ends_N"]) < 1e-9
    # The stance plan's liftoff state carries the flight to the desired apex.
    assert report["flight"]["apex_m"] == pytest.approx(0.8, abs=1e-6)


def test_demo_reports_an_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert demo.main(["--out", str(blocker / "sub")]) == demo.EXIT_IO
    assert "cannot create the output directory" in capsys.readouterr().err
