"""The hopper-sim CLI writes metrics and the paper's figures."""

import json

from jobs.simulate import main


def test_cli_writes_metrics_and_figures(tmp_path):
    status = main(["--hops", "3", "--noise", "0", "--out", str(tmp_path)])
    assert status == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m["runs"]) == {"pd", "bvp"} and m["jerk_ratio_flight_peak"] > 1
    assert len(list(tmp_path.glob("fig*_*.png"))) == 6


def test_cli_rejects_bad_noise(tmp_path):
    assert main(["--noise", "-1", "--out", str(tmp_path)]) == 2
