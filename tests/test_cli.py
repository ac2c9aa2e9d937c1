"""The ``trajrep`` command line: argument errors, the JSON records, the files written."""

import json
import math
import subprocess
import sys

import jax
import numpy as np
import pytest

import trajrep
from trajrep import cli

jax.config.update("jax_enable_x64", True)

N = 100
STATUSES = {s.name.lower() for s in trajrep.Status}
KEYS = {
    "simulation", "method", "status", "error_initial", "error_final", "error_final_components",
    "theta_final", "steps", "evaluations", "compile_s", "solve_s", "max_tracking_error",
    "decay_rate", "gamma", "samples",
}  # fmt: skip
FIGURES = {
    1: ["controls", "path", "errors", "outputs", "convergence"],
    2: ["controls", "path", "errors", "states_position", "states_orientation", "convergence"],
    3: ["controls", "path", "errors", "states_position", "states_orientation", "convergence"],
}


def check_record(rec, simulation, gamma):
    assert KEYS <= rec.keys()
    assert rec["simulation"] == simulation
    assert rec["status"] in STATUSES
    assert rec["samples"] == N
    assert rec["gamma"] == gamma
    assert 0 < rec["error_final"] < rec["error_initial"]
    assert math.isclose(rec["error_final"], sum(rec["error_final_components"]), rel_tol=1e-12)
    assert rec["steps"] > 0 and rec["evaluations"] >= rec["steps"]
    assert rec["theta_final"] > 0
    assert rec["compile_s"] >= 0 and rec["solve_s"] > 0
    assert rec["max_tracking_error"] >= 0
    # The θ-flow follows the decay law (11): the fitted rate is the commanded γ.
    assert rec["decay_rate"] == pytest.approx(gamma, rel=0.05)


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    assert cli.main(["reproduce", "all", "--out", str(out), "--samples", str(N), "--quiet"]) == 0
    return out


def test_reproduce_writes_every_figure_and_summary(reproduced):
    expected = {f"sim{k}_{name}.png" for k, names in FIGURES.items() for name in names}
    written = {p.name for p in reproduced.glob("*.png")}
    assert written == expected
    for name in expected:
        data = (reproduced / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    summary = json.loads((reproduced / "summary.json").read_text())
    assert summary["samples"] == N and summary["method"] == "flow"
    records = summary["simulations"]
    assert [r["simulation"] for r in records] == [1, 2, 3]
    for rec, gamma in zip(records, (3.0, 4.0, 4.0), strict=True):
        check_record(rec, rec["simulation"], gamma)
        assert sorted(rec["figures"]) == sorted(
            f"sim{rec['simulation']}_{n}.png" for n in FIGURES[rec["simulation"]]
        )
    # K2 (Simulation 2) keeps one error component per output.
    assert len(records[1]["error_final_components"]) == 3
    assert len(records[0]["error_final_components"]) == 1


def test_solve_prints_table_progress_and_json(reproduced, tmp_path, capsys):
    path = tmp_path / "sub" / "sol.json"
    assert cli.main(["solve", "--simulation", "2", "--samples", str(N), "--json", str(path)]) == 0
    captured = capsys.readouterr()
    rec = json.loads(path.read_text())
    check_record(rec, 2, 4.0)
    assert rec["method"] == "flow"
    assert rec["status"] in captured.out and "e_T final" in captured.out
    assert "simulation 2" in captured.err  # the progress bar


def test_solve_method_and_gamma(tmp_path, capsys):
    path = tmp_path / "euler.json"
    args = ["solve", "--simulation", "1", "--method", "euler", "--gamma", "2"]
    assert cli.main([*args, "--samples", str(N), "--json", str(path), "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet silences the progress bar
    rec = json.loads(path.read_text())
    check_record(rec, 1, 2.0)
    assert rec["method"] == "euler" and rec["paper_class"] == 2


def test_solve_multiple_shooting_with_a_penalty(tmp_path, capsys):
    path = tmp_path / "ms.json"
    args = ["solve", "--simulation", "1", "--method", "multiple-shooting", "--rho", "1e-2"]
    assert cli.main([*args, "--samples", str(N), "--json", str(path), "--quiet"]) == 0
    rec = json.loads(path.read_text())
    assert rec["method"] == "multiple-shooting" and rec["status"] == "converged"
    # The objective carries the penalty; the certified tracking error matches the solver's.
    assert rec["objective"] > rec["error_final"] > 0
    assert abs(rec["error_certified"] / rec["error_final"] - 1) < 2e-2


def test_python_dash_m(tmp_path):
    path = tmp_path / "sim2.json"
    cmd = [sys.executable, "-m", "trajrep", "solve", "--simulation", "2", "--samples", "50"]
    proc = subprocess.run(
        [*cmd, "--quiet", "--json", str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    rec = json.loads(path.read_text())
    assert rec["simulation"] == 2 and rec["samples"] == 50
    assert rec["status"] in STATUSES and rec["error_final"] < rec["error_initial"]


@pytest.mark.parametrize(
    "argv, name",
    [
        (["solve", "--simulation", "4"], "--simulation"),
        (["solve", "--simulation", "two"], "--simulation"),
        (["solve"], "--simulation"),
        (["reproduce", "5"], "simulation"),
        (["solve", "--simulation", "2", "--samples", "1"], "--samples"),
        (["solve", "--simulation", "2", "--samples", "1.5"], "--samples"),
        (["reproduce", "--samples", "x"], "--samples"),
        (["solve", "--simulation", "2", "--gamma", "0"], "--gamma"),
        (["solve", "--simulation", "2", "--gamma", "-1"], "--gamma"),
        (["solve", "--simulation", "2", "--gamma", "abc"], "--gamma"),
        (["solve", "--simulation", "2", "--gamma", "nan"], "--gamma"),
        (["solve", "--simulation", "2", "--method", "newton"], "--method"),
    ],
)
def test_bad_arguments_exit_2(argv, name, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err  # one line
    assert name in err and "error" in err


def test_decay_rate_fits_the_exponential_stretch():
    theta = np.linspace(0.0, 2.0, 41)
    e = 5.0 * np.exp(-3.0 * theta)
    assert cli.decay_rate(theta, e, 3.0) == pytest.approx(3.0, rel=1e-12)
    # A saturated tail (the paper's Simulation 1) is left out of the fit.
    saturated = np.maximum(e, 5.0 * np.exp(-3.0))
    assert cli.decay_rate(theta, saturated, 3.0) == pytest.approx(3.0, rel=1e-6)
    # Off the law from the start: at least 3 points are still fitted.
    assert cli.decay_rate(theta, 5.0 * np.exp(-1.0 * theta), 3.0) == pytest.approx(1.0)
    assert cli.decay_rate(theta[:1], e[:1], 3.0) is None
