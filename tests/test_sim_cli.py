"""The hopper-sim CLI writes metrics and the paper's figures."""

import json

import pytest

from jobs.simulate import EXIT_IO, EXIT_USAGE, main


def test_cli_writes_metrics_and_figures(tmp_path, capsys):
    status = main(["--hops", "3", "--noise", "0", "--out", str(tmp_path)])
    assert status == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["pd", "bvp"]
    assert any(line.startswith("paper's jerk at touchdown, max") for line in table)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m["runs"]) == {"pd", "bvp"} and m["jerk_ratio_flight_peak"] > 1
    for run in m["runs"].values():
        assert len(run["paper_jerk"]["touchdown"]["values"]) == 3
        assert len(run["jumps"]["touchdown"]["dgamma"]["values"]) == 3
        assert run["actuation"]["unloaded"] == 0 and "rms" in run["jerk"]["all"]
    assert len(list(tmp_path.glob("fig*_*.png"))) == 6


def test_cli_rejects_bad_noise(tmp_path):
    assert main(["--noise", "-1", "--out", str(tmp_path)]) == EXIT_USAGE


@pytest.mark.parametrize("seed", ["-1", "1.5", "abc"])
def test_cli_rejects_bad_seed(tmp_path, capsys, seed):
    with pytest.raises(SystemExit) as exc:
        main(["--seed", seed, "--out", str(tmp_path)])
    assert exc.value.code == EXIT_USAGE
    err = capsys.readouterr().err
    assert "--seed: must be a non-negative integer" in err and "Traceback" not in err


def test_cli_unwritable_out_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    status = main(["--hops", "1", "--no-figures", "--out", str(blocker / "sub")])
    assert status == EXIT_IO
    err = capsys.readouterr().err.strip()
    assert err.startswith("hopper-sim: cannot write the output") and "\n" not in err
