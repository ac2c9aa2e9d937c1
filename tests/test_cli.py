"""The ``trajrep`` command line: argument errors, the JSON records, the files written,
the exit statuses, the help text."""

import json
import math
import os
import pathlib
import re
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


def expected_exit(records):
    """The documented exit status (``trajrep --help``): 3 a solve did not succeed, else 4 a
    result failed its certificate, else 0."""
    if any(r["status"] not in ("converged", "saturated", "unresolved") for r in records):
        return 3
    if any(r["certified"] is not True for r in records):
        return 4
    return 0


def trajrep_cli(*args, env=None, timeout=180):
    """Run ``python -m trajrep ARGS`` in a fresh process (exit status, stdout, stderr)."""
    env = None if env is None else {**os.environ, **env}
    return subprocess.run(
        [sys.executable, "-m", "trajrep", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def trajrep_main(capsys, *args):
    """``cli.main(ARGS)`` in this process, as a finished process (exit status, stdout, stderr):
    what a fresh process adds (imports, the process setup) is tested by the runs above."""
    capsys.readouterr()
    try:
        status = cli.main(list(args))
    except SystemExit as exc:
        status = exc.code
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), status, out, err)


def one_line_error(proc, *words):
    """``proc`` failed with status 2 and one line on stderr naming ``words``, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("trajrep solve: error: "), proc.stderr
    for word in words:
        assert word in proc.stderr, (word, proc.stderr)
    assert proc.stdout == ""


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
    status = cli.main(["reproduce", "all", "--out", str(out), "--samples", str(N), "--quiet"])
    # The exit status reports any simulation that did not succeed; the files are written anyway.
    summary = json.loads((out / "summary.json").read_text())
    assert status == summary["exit_status"] == expected_exit(summary["simulations"])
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
    status = cli.main(["solve", "--simulation", "2", "--samples", str(N), "--json", str(path)])
    captured = capsys.readouterr()
    rec = json.loads(path.read_text())
    assert status == expected_exit([rec])
    check_record(rec, 2, 4.0)
    assert rec["method"] == "flow"
    assert rec["status"] in captured.out and "e_T final" in captured.out
    assert rec["reason"] in captured.out and "certified" in captured.out
    assert "simulation 2" in captured.err  # the progress bar


def test_solve_method_and_gamma(tmp_path, capsys):
    path = tmp_path / "euler.json"
    # The paper's explicit Euler: its rate is γ (the linearly implicit one follows its own law).
    args = ["solve", "--simulation", "1", "--method", "euler-explicit", "--gamma", "2"]
    status = cli.main([*args, "--samples", str(N), "--json", str(path), "--quiet"])
    assert capsys.readouterr().err == ""  # --quiet silences the progress bar
    rec = json.loads(path.read_text())
    assert status == expected_exit([rec])
    check_record(rec, 1, 2.0)
    assert rec["method"] == "euler-explicit" and rec["paper_class"] == 2


def test_solve_multiple_shooting_with_a_penalty(tmp_path, capsys):
    path = tmp_path / "ms.json"
    args = ["solve", "--simulation", "1", "--method", "multiple-shooting", "--rho", "1e-2"]
    assert cli.main([*args, "--samples", str(N), "--json", str(path), "--quiet"]) == 0
    rec = json.loads(path.read_text())
    assert rec["method"] == "multiple-shooting" and rec["status"] == "converged"
    assert rec["certified"] is True
    # The objective carries the penalty; the certified tracking error matches the solver's.
    assert rec["objective"] > rec["error_final"] > 0
    assert abs(rec["error_certified"] / rec["error_final"] - 1) < 2e-2


def test_python_dash_m(tmp_path):
    path = tmp_path / "sim2.json"
    # At N: the solve compiled in this run already (reproduce), loaded from the cache.
    proc = trajrep_cli(
        "solve", "--simulation", "2", "--samples", str(N), "--quiet", "--json", str(path)
    )
    rec = json.loads(path.read_text())
    assert proc.returncode == expected_exit([rec]), proc.stderr
    assert rec["simulation"] == 2 and rec["samples"] == N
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
        (["solve", "4"], "K"),
        (["solve", "2", "--simulation", "3"], "--simulation"),
        (["solve", "2", "--gamma", "1e300"], "--gamma"),
        (["solve", "2", "--gamma", "1e-7"], "--gamma"),
        (["solve", "3", "--method", "lbfgs", "--gamma", "2"], "--gamma"),
        (["reproduce", "1", "--quiet", "--out", "/dev/null/x"], "--out"),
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


# ------------------------------------------------------------ the findings of a user's session


@pytest.mark.parametrize(
    "args, words",
    [
        (
            ["--method", "gauss-newton"],
            ["--method", "GaussNewton minimises the scalar task map K1"],
        ),
        (["--method", "lm"], ["--method", "LevenbergMarquardt minimises the scalar task map K1"]),
        (["--method", "multiple-shooting"], ["--method", "MultipleShooting minimises"]),
        (["--rho", "1"], ["--rho", "control_penalty applies to the scalar task map K1"]),
    ],
)
def test_a_method_or_penalty_that_does_not_apply_is_a_usage_error(args, words, capsys):
    # trajrep's input checks (before tracing) reject K1-only methods and the penalty on K2:
    # one line on stderr and exit status 2, not a traceback and status 1.
    proc = trajrep_main(capsys, "solve", "--simulation", "2", *args, "--samples", "20", "--quiet")
    one_line_error(proc, "Simulation 2", *words)


def test_k1_only_marks_agree_with_the_solvers_checks(monkeypatch):
    sims = {k: trajrep.paper.simulation(k, num_steps=20) for k in (1, 2)}
    for method in cli.METHODS.values():
        solver = method.solver(sims[1])
        solver.check(sims[1].problem)  # every method applies to Simulation 1 (K1)
        if method.k1_only:
            with pytest.raises(TypeError, match="K1"):
                solver.check(sims[2].problem)
        else:
            solver.check(sims[2].problem)
    assert cli.K1_ONLY == ("gauss-newton", "lm", "multiple-shooting")
    monkeypatch.setenv("COLUMNS", "200")  # one line per method in the help
    text = cli.build_parser().commands["solve"].format_help()
    rows = {line.split()[0]: line for line in text.splitlines() if line.startswith("  ")}
    assert {name for name in cli.METHODS if rows[name].endswith("[K1 only]")} == set(cli.K1_ONLY)
    flat = " ".join(text.split())
    assert "gauss-newton, lm, multiple-shooting minimise K1" in flat  # the --method help


def test_gamma_range_and_a_robust_decay_rate(capsys):
    proc = trajrep_main(capsys, "solve", "1", "--gamma", "1e300", "--samples", "20", "--quiet")
    one_line_error(proc, "--gamma", "[1e-06, 1e+06]", "'1e300'")
    # decay_rate never raises: the θ-scale of γ = 1e300 (the SVD failure), overflow, non-finite.
    theta = np.linspace(0.0, 2.0, 41)
    e = 5.0 * np.exp(-3.0 * theta)
    assert cli.decay_rate(theta * 1e-300, e, 3e300) == pytest.approx(3e300, rel=1e-9)
    assert cli.decay_rate(theta * 1e-310, e, 3e310) is None  # the rate overflows
    assert cli.decay_rate(theta, e, 1e308) == pytest.approx(3.0)  # γθ overflows: 3 points
    for gamma in (math.inf, math.nan, 0.0, -1.0):
        assert cli.decay_rate(theta, e, gamma) is None
    assert cli.decay_rate(np.zeros(5), e[:5], 3.0) is None  # θ all at one value
    assert cli.decay_rate(theta, np.full(41, np.inf), 3.0) is None
    assert cli.decay_rate(theta, np.where(theta > 0.5, np.nan, e), 3.0) == pytest.approx(3.0)


def test_a_diverged_solve_shows_no_result_and_exits_3(tmp_path, capsys):
    path = tmp_path / "diverged.json"
    # A penalty weight of 1e300 overflows the first θ-step: non-finite, whatever the adjoint.
    args = ["solve", "1", "--rho", "1e300", "--samples", "50", "--quiet", "--json"]
    args.append(str(path))
    proc = trajrep_main(capsys, *args)
    assert proc.returncode == 3, proc.stderr
    rec = json.loads(path.read_text())
    assert rec["status"] == "diverged" and rec["reason"] and "diverged" in rec["message"]
    for key in cli.RESULT_FIELDS:
        assert rec[key] is None or rec[key] == [None] * len(rec[key]), key
    assert rec["error_initial"] > 0  # the input is still reported
    header, _, row, *notes = proc.stdout.splitlines()
    cells = dict(zip(re.split(r"\s{2,}", header), re.split(r"\s{2,}", row), strict=True))
    assert cells["status"] == "diverged" and cells["stop"] == rec["reason"]
    assert cells["e_T final"] == cells["e_T certified"] == cells["certified"] == "-"
    assert any("diverged" in note and "no result" in note for note in notes)


def test_exit_status_scheme():
    def rec(status, certified=True):
        return {"status": status, "certified": certified}

    assert cli.exit_status([rec("converged"), rec("saturated")]) == 0
    for status in ("stalled", "max_steps", "theta_max", "diverged"):
        assert cli.exit_status([rec("converged"), rec(status)]) == 3
    assert cli.exit_status([rec("converged", False)]) == 4
    assert cli.exit_status([rec("converged", None)]) == 4
    assert cli.exit_status([rec("max_steps", False)]) == 3  # 3 wins over 4
    assert set(cli.EXIT_CODES) == {0, 1, 2, 3, 4, 5, 130}


def test_a_result_that_fails_its_certificate_is_flagged_and_exits_4(capsys):
    # The θ-flow on Simulation 1 at N = 20 ends where the grid stops resolving the control,
    # at an error that the accurate re-integration misses by 0.5 % (the tolerance: 0.1 %).
    proc = trajrep_main(capsys, "solve", "1", "--samples", "20", "--quiet")
    header, _, row, *notes = proc.stdout.splitlines()
    cells = dict(zip(re.split(r"\s{2,}", header), re.split(r"\s{2,}", row), strict=True))
    assert cells["status"] == "unresolved" and cells["stop"] == "grid"
    assert cells["certified"] == "FAIL"
    assert proc.returncode == 4, proc.stderr
    assert any("certificate FAILED" in note for note in notes)


def test_help_wraps_at_spaces_only_and_solve_takes_a_positional(capsys, monkeypatch):
    for columns in ("60", "100"):
        monkeypatch.setenv("COLUMNS", columns)
        proc = trajrep_main(capsys, "solve", "--help")
        assert proc.returncode == 0
        assert "multiple-shootinglifted" not in proc.stdout
        assert re.search(r"\n  multiple-shooting {2,}lifted", proc.stdout)
        assert not re.search(r"[A-Za-z]-\n", proc.stdout), proc.stdout  # no "gauss-" / "newton"
        assert "exit status:" in proc.stdout and "\n  3  " in proc.stdout
    proc = trajrep_main(capsys, "solve", "2", "--simulation", "3", "--samples", "20", "--quiet")
    one_line_error(proc, "--simulation", "conflicts")


def test_verbose_says_where_the_time_goes(tmp_path):
    # The positional K and --simulation K (the same) are accepted together.
    path = tmp_path / "v.json"
    args = ["solve", "2", "--simulation", "2", "--samples", "20", "--quiet", "--verbose"]
    proc = trajrep_cli(*args, "--json", str(path))
    rec = json.loads(path.read_text())
    assert rec["simulation"] == 2 and proc.returncode == expected_exit([rec])
    lines = proc.stderr.splitlines()
    assert len(lines) == 4 and all(line.startswith("trajrep: ") for line in lines), lines
    assert re.search(r"setup: XLA_FLAGS .*; compilation cache ", lines[0])
    assert re.search(r"startup \d+\.\d\d s .*imports of jax and trajrep", lines[1])
    assert re.search(
        r"simulation 2 \(flow\): first call \d+\.\d\d s \(trace \d+\.\d\d s \+ lower "
        r"\d+\.\d\d s \+ (XLA compile|loaded from the compilation cache) \d+\.\d\d s \+ "
        r"solve and the rest\), solve \d+\.\d{3} s \(a second, compiled call\), "
        r"certification \d+\.\d\d s",
        lines[2],
    )
    assert re.search(r"total \d+\.\d\d s since the process started", lines[3])
    parts = rec["first_call_parts"]
    assert parts["trace_s"] > 0 and sum(parts.values()) < rec["first_call_s"]
    assert rec["certify_s"] > 0 and rec["first_call_s"] > rec["solve_s"] > 0
    # A second process loads the solve's and the certificate's programs that the first
    # stored beside the compilation cache: the same record, and the solver is not traced.
    again = trajrep_cli(*args, "--json", str(tmp_path / "again.json"))
    rec2 = json.loads((tmp_path / "again.json").read_text())
    assert again.returncode == proc.returncode
    assert rec2["first_call_parts"]["trace_s"] < 0.1 * parts["trace_s"]
    timing = {"first_call_s", "compile_s", "solve_s", "solve_s_per_step", "certify_s"}
    timing.add("first_call_parts")
    assert {k: v for k, v in rec2.items() if k not in timing} == {
        k: v for k, v in rec.items() if k not in timing
    }


@pytest.mark.parametrize("where", ["a file", "under a file", "/proc"])
def test_an_unusable_cache_directory_is_a_usage_error(where, tmp_path, capsys, monkeypatch):
    # Before anything is solved: one line naming the variable and the path, exit status 2
    # (a fresh process for one; in this one the setup fails before it changes anything).
    file = tmp_path / "a_file"
    file.write_text("")
    path = {"a file": file, "under a file": file / "cache", "/proc": pathlib.Path("/proc")}[where]
    if where == "/proc" and not path.is_dir():
        pytest.skip("no /proc (a directory that even root cannot write to)")
    args = ["solve", "3", "--samples", "20", "--quiet"]
    if where == "a file":
        proc = trajrep_cli(*args, env={"TRAJREP_CACHE_DIR": str(path)})
    else:
        monkeypatch.setenv("TRAJREP_CACHE_DIR", str(path))
        proc = trajrep_main(capsys, *args)
    one_line_error(proc, "TRAJREP_CACHE_DIR", str(path))


# ------------------------------------------ output paths, interrupts, memory: one line each


def no_solve(monkeypatch):
    """Make any solve fail the test: the errors below are found before it."""
    monkeypatch.setattr(cli, "run", lambda *a, **k: pytest.fail("the command solved"))


def one_line(proc, code, prefix, *words):
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith(prefix), proc.stderr
    for word in words:
        assert word in proc.stderr, (word, proc.stderr)


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "somefile"
    path.write_text("not a directory")
    return path


def test_unwritable_json_and_out_are_refused_before_the_solve(a_file, capsys, monkeypatch):
    no_solve(monkeypatch)
    target = a_file / "sub" / "rec.json"  # under a regular file: unwritable, even for root
    proc = trajrep_main(capsys, "solve", "1", "--samples", "20", "--quiet", "--json", str(target))
    one_line_error(proc, "argument --json", f"cannot write {str(target)!r}", "Not a directory")
    proc = trajrep_main(capsys, "reproduce", "1", "--samples", "20", "--out", str(a_file))
    one_line(proc, 2, "trajrep reproduce: error: ", f"argument --out: {str(a_file)!r} is a file")
    sub = a_file / "sub"
    proc = trajrep_main(capsys, "reproduce", "1", "--samples", "20", "--out", str(sub))
    one_line(proc, 2, "trajrep reproduce: error: ", f"--out: cannot write into {str(sub)!r}")
    assert a_file.read_text() == "not a directory"


@pytest.mark.skipif(not os.path.isdir("/sys"), reason="no /sys (Linux's sysfs) here")
def test_a_read_only_out_directory_is_refused_before_the_solve(capsys, monkeypatch):
    # Linux's /sys exists and takes no new files, root's included (tried first).
    probe = "/sys/trajrep-probe"
    try:
        open(probe, "x").close()
    except OSError:
        pass
    else:
        os.unlink(probe)
        pytest.skip("/sys takes new files here")
    no_solve(monkeypatch)
    proc = trajrep_main(capsys, "reproduce", "1", "--samples", "20", "--out", "/sys")
    one_line(proc, 2, "trajrep reproduce: error: ", "argument --out: cannot write into '/sys'")


def test_an_interrupt_exits_130_with_one_line(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run", interrupted)
    summary = tmp_path / "summary.json"
    summary.write_text("previous")
    proc = trajrep_main(capsys, "reproduce", "1", "--samples", "20", "--out", str(tmp_path))
    assert proc.returncode == cli.EXIT_INTERRUPTED == 130
    assert proc.stderr.splitlines()[-1:] == ["trajrep: interrupted"] and "Traceback" not in (
        proc.stderr
    )
    assert summary.read_text() == "previous"  # nothing half-written
    proc = trajrep_main(capsys, "solve", "1", "--samples", "20", "--quiet")
    assert (proc.returncode, proc.stderr) == (130, "trajrep: interrupted\n")


def test_out_of_memory_exits_5_with_one_line(capsys, monkeypatch):
    message = "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1.2e10 bytes."

    def exhausted(*args, **kwargs):
        raise jax.errors.JaxRuntimeError(message + "\nBufferAssignment OOM Debugging ...")

    monkeypatch.setattr(cli, "run", exhausted)
    proc = trajrep_main(capsys, "solve", "1", "--samples", "20", "--quiet")
    assert proc.returncode == cli.EXIT_MEMORY == 5
    assert proc.stderr == (
        f"trajrep: out of memory: {message} (try a smaller --multistart or --samples)\n"
    )
    # Any other runtime error is an internal error: its traceback is kept.
    monkeypatch.setattr(cli, "run", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("bug")))
    with pytest.raises(RuntimeError, match="bug"):
        cli.main(["solve", "1", "--samples", "20", "--quiet"])


def test_a_multistart_that_cannot_fit_is_refused_up_front(capsys, monkeypatch):
    no_solve(monkeypatch)
    monkeypatch.setattr(cli, "device_memory", lambda: (128 * 2**30, "machine"))
    proc = trajrep_main(capsys, "solve", "3", "--multistart", "1000000", "--quiet")
    one_line_error(
        proc,
        "argument --multistart: 1000000 starts need at least",
        "GiB",
        "more than the machine's 128 GiB",
        "at most",
    )
    # A batch that fits is let through (to the solve, here refused by no_solve's stand-in).
    monkeypatch.setattr(cli, "run", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    proc = trajrep_main(capsys, "solve", "3", "--multistart", "100", "--quiet")
    assert proc.returncode == 130


@pytest.mark.parametrize("k, method", [(3, "flow"), (2, "flow"), (1, "gauss-newton")])
def test_start_bytes_is_the_size_of_a_start_and_its_solution(k, method):
    # The lower bound of the refusal above, against the Solution's own shapes (nothing runs).
    sim, solver = cli.prepare(k, cli.METHODS[method], 20)
    shapes = jax.eval_shape(lambda: trajrep.solve(sim.problem, solver))
    solution = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(shapes))
    assert cli.start_bytes(sim.problem, solver) == solution + 2 * sim.problem.u0.nbytes
    # Sized at another N without building that grid.
    small, _ = cli.prepare(k, cli.METHODS[method], 5)
    assert cli.start_bytes(small.problem, solver, 20) == cli.start_bytes(sim.problem, solver)


def test_start_bytes_of_a_legendre_control_does_not_grow_with_n():
    method = cli.METHODS["flow-legendre"]
    sim, solver = cli.prepare(1, method, 20)
    assert np.shape(sim.problem.u0)[0] != 21  # coefficients, not samples
    grow = cli.start_bytes(sim.problem, solver, 21) - cli.start_bytes(sim.problem, solver)
    system = sim.problem.system
    # One more node: ts, controls, states, outputs, desired; the coefficients stay.
    assert grow == 8 * (1 + system.control_dim + system.state_dim + 2 * system.output_dim)


def test_a_grid_that_cannot_fit_is_refused_before_it_is_built(capsys, monkeypatch):
    no_solve(monkeypatch)
    monkeypatch.setattr(cli, "device_memory", lambda: (16 * 2**30, "machine"))
    # N = 10**9: the grid's nodes alone would be 8 GB, allocated before any check of theirs.
    proc = trajrep_main(capsys, "solve", "1", "--samples", str(10**9), "--quiet")
    one_line_error(proc, "argument --samples: N = 1000000000 needs at least", "16 GiB")
