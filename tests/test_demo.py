"""The main job (``make demo``) end to end with fast settings: a real build, a real service."""

from __future__ import annotations

import json
import subprocess

import pytest
from library_runs import default_library

from jobs import demo, study

# a generous deadline: a loaded CI machine must not turn the served plans into fallbacks
FAST = ["--hops", "4", "--seeds", "1", "--shift-points", "2", "--deadline", "0.5", "--no-progress"]


def test_the_build_step_builds_and_validates_a_missing_library():
    path, info = default_library()
    assert info["built"] and info["valid"] and info["problems"] == []
    assert info["converged"] == info["entries"] == 125
    again = demo.ensure_library(path, progress=False, workers=1)
    assert not again["built"] and again["valid"]


def test_demo_runs_the_three_controllers_and_reports(tmp_path, capsys):
    path, _ = default_library()
    out = tmp_path / "demo"
    assert demo.main(["--library", str(path), "--out", str(out), *FAST]) == demo.EXIT_OK
    printed = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["bvp_cost"] == "library"  # the BVP solves the library's own problem
    # one table: a column per controller and condition, the rows the issue names
    header = next(line for line in printed.splitlines() if "library n0" in line)
    assert header.split() == [
        "library",
        "n0",
        "pd",
        "n0",
        "bvp",
        "n0",
        "library",
        "n1",
        "pd",
        "n1",
        "bvp",
        "n1",
    ]
    for row in (
        "paper's jerk at touchdown",
        "|Δτ| at liftoff",
        "peak hip torque",
        "peak leg force",
        "touchdown-angle error",
        "apex height error",
        "max |ψ|",
        "time per touchdown",
        "hops completed",
        "failures",
    ):
        assert row in printed
    cells = report["table"]
    assert cells["hops completed"] == {k: "4" for k in cells["hops completed"]}
    # the service ran as a subprocess and exited cleanly on SIGTERM
    assert report["service"]["exit_code"] == 0
    assert not report["library"]["built"]
    names = {c["name"] for c in report["criteria"]}
    assert "|Δτ| at liftoff, PD / library" in names and "|Δγ̇| at touchdown (rad/s)" in names
    lib = next(r for r in report["runs"] if r["controller"] == "library" and r["noise_level"] == 0)
    assert lib["row"]["plans_library"] >= 4
    assert report["shift_cost"]["points"] >= 1
    # the correction meets the fresh solve's boundary conditions: ΔT stays at solver level
    assert report["shift_cost"]["shifted"]["T"]["max"] < 1e-3
    for name in ("torque", "leg_rate_touchdown", "body_angle", "phase_change_time"):
        assert (out / f"{name}.png").stat().st_size > 0


def test_the_service_is_stopped_when_a_step_fails():
    path, _ = default_library()
    with pytest.raises(RuntimeError, match="a step failed"):
        with study.serve(path) as (url, proc):
            assert proc.poll() is None
            raise RuntimeError("a step failed")
    assert proc.returncode == 0  # SIGTERM, drained, exit 0


def test_a_service_that_cannot_start_is_reported(tmp_path):
    bad = tmp_path / "not-a-library.h5"
    bad.write_text("no")
    with pytest.raises(study.ServiceStartError):
        with study.serve(bad, ready_timeout=1.0):
            pass


@pytest.mark.parametrize(
    "argv",
    [
        ["--hops", "0"],
        ["--seeds", "a"],
        ["--workers", "0"],
        ["--deadline", "-1"],
        ["--bvp-cost", "x"],
    ],
)
def test_bad_options_are_one_line_and_exit_3(argv, tmp_path, capsys):
    assert demo.main([*argv, "--out", str(tmp_path)]) == demo.EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert err.startswith("hopper-demo: error:") and "\n" not in err


def test_demo_reports_an_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert demo.main(["--out", str(blocker / "sub")]) == demo.EXIT_IO
    assert "cannot create the output directory" in capsys.readouterr().err


def test_make_demo_calls_the_demo():
    text = subprocess.run(["make", "-n", "demo"], capture_output=True, text=True, check=True)
    assert "hopper-demo" in text.stdout
