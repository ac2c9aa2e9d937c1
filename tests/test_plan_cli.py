"""``trajrep plan``: the listing, the JSON record against ``trajrep.solve``, the exit statuses
(a failed solve is no plan), the usage errors; and ``trajrep.plot``'s planning figures: the
obstacles, the state and control bounds, the vehicle along the path, the GIF.

Every distinct problem compiles a program of its own (~8 s on 2 cores): the tests share
one, three_obstacles at N = 20, solved once by the CLI in this process (``module``
fixture); ``trajrep.solve`` on the same problem and the same problem with other bound
values (``equinox.tree_at``) reuse that compiled program. The other problems' figures are
drawn from made-up trajectories, without a solve.
"""

import contextlib
import io
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import trajrep  # noqa: E402
from trajrep import cli, plot  # noqa: E402

jax.config.update("jax_enable_x64", True)

NAME, N = "three_obstacles", 20
FIELDS = {
    "problem", "N", "solver", "status", "success", "reason", "message", "objective",
    "max_violation", "violations", "iterations", "steps", "rejected", "time_s", "first_call_s",
    "compile_s", "figures", "gif",
}  # fmt: skip
KINDS = {"control", "state", "path", "terminal"}


def run_cli(argv):
    """``cli.main(argv)`` in this process: (exit status, stdout)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = cli.main(argv)
    return status, out.getvalue()


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """``trajrep plan three_obstacles --samples 20 --json --out DIR --gif FILE --frames 6``."""
    out = tmp_path_factory.mktemp("plan")
    gif = out / "anim" / "three_obstacles.gif"
    argv = ["plan", NAME, "--samples", str(N), "--json", "--out", str(out), "--gif", str(gif)]
    status, stdout = run_cli([*argv, "--frames", "6", "--quiet"])
    return status, json.loads(stdout), out, gif


@pytest.fixture(scope="module")
def solved(planned):
    """The same problem solved by the library (the CLI's compiled program, reused)."""
    problem = trajrep.planning.three_obstacles(N)
    return problem, trajrep.solve(problem, trajrep.InteriorPoint())


def slow(problem):
    """``|speed| <= 0.1`` for 5 s: the goal 4.2 m away is out of reach (the same program)."""
    return eqx.tree_at(
        lambda p: (p.constraints.u_lower, p.constraints.u_upper),
        problem,
        (jnp.array([0.0, -3.0]), jnp.array([0.1, 3.0])),
    )


# --------------------------------------------------------------------------- the CLI


def test_json_record_matches_the_library(planned, solved):
    status, rec, _, _ = planned
    problem, sol = solved
    assert status == 0
    assert FIELDS <= rec.keys()
    assert rec["problem"] == NAME and rec["N"] == N and rec["solver"] == "interior-point"
    assert rec["status"] == "converged" and rec["success"] is True
    assert rec["reason"] == sol.reason_name and rec["message"] == sol.message
    # The same problem and solver: the same objective, to the last bits.
    assert rec["objective"] == pytest.approx(float(sol.error_final[0]), rel=1e-12)
    assert set(rec["violations"]) == KINDS
    assert rec["max_violation"] == max(rec["violations"].values())
    assert 0 <= rec["max_violation"] <= 1e-8
    viol = problem.constraints.violations(sol.states, sol.controls, sol.ts)
    for kind, value in viol.items():
        assert rec["violations"][kind] == pytest.approx(float(value), abs=1e-12)
    assert rec["iterations"] == rec["steps"] + rec["rejected"]
    assert rec["iterations"] == int(sol.num_steps + sol.num_rejected) > 0
    # time_s is a second, compiled call: far below the first, which compiles.
    assert 0 < rec["time_s"] < rec["first_call_s"]
    assert rec["compile_s"] == pytest.approx(rec["first_call_s"] - rec["time_s"])


def test_files_written(planned):
    _, rec, out, gif = planned
    assert sorted(rec["figures"]) == [f"{NAME}_controls.png", f"{NAME}_path.png"]
    for name in rec["figures"]:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert rec["gif"] == str(gif)
    from PIL import Image

    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 6
    assert gif.stat().st_size < 1_000_000


def test_summary_without_json(solved, capsys):
    status = cli.main(["plan", NAME, "--samples", str(N)])  # compiled: the same program
    captured = capsys.readouterr()
    assert status == 0
    assert f"{NAME} (N = {N}, interior-point): converged [" in captured.out
    assert "objective" in captured.out and "max violation" in captured.out
    assert "Traceback" not in captured.err and f"{NAME}: " in captured.err  # progress bar
    with pytest.raises(json.JSONDecodeError):
        json.loads(captured.out)


def test_json_file_and_a_json_flag_before_the_name(solved, tmp_path, capsys):
    path = tmp_path / "rec.json"
    assert cli.main(["plan", NAME, "--samples", str(N), "--json", str(path), "--quiet"]) == 0
    assert "converged" in capsys.readouterr().out  # the summary
    assert json.loads(path.read_text())["status"] == "converged"
    # "--json NAME": the name is not taken for a file name.
    status, stdout = run_cli(["plan", "--samples", str(N), "--quiet", "--json", NAME])
    assert status == 0 and json.loads(stdout)["problem"] == NAME
    assert not (tmp_path / NAME).exists()


def test_an_infeasible_plan_is_no_result_and_exits_3(solved, monkeypatch, tmp_path):
    monkeypatch.setitem(trajrep.planning.PROBLEMS, "slow", lambda n=N: slow(solved[0]))
    status, stdout = run_cli(["plan", "slow", "--json", "--quiet"])
    rec = json.loads(stdout)
    assert status == cli.EXIT_UNSUCCESSFUL == 3
    assert rec["status"] == "infeasible" and rec["success"] is False
    assert rec["max_violation"] == rec["violations"]["terminal"] > 1.0  # the goal is missed
    status, stdout = run_cli(["plan", "slow", "--quiet", "--out", str(tmp_path)])
    assert status == 3
    assert "did not succeed: infeasible" in stdout and "no plan" in stdout
    assert "objective" not in stdout  # not shown as a result
    # The figures are written, their titles say it is not a plan.
    assert (tmp_path / "slow_path.png").exists()


def test_listing(capsys):
    for argv in (["plan"], ["plan", "--list"]):
        assert cli.main(argv) == 0
        lines = capsys.readouterr().out.splitlines()
        assert len(lines) == len(trajrep.planning.PROBLEMS)
        for line, name in zip(lines, trajrep.planning.PROBLEMS, strict=True):
            assert line.startswith(name + " ")
        by_name = {line.split()[0]: line for line in lines}
        assert "  N = 100  " in by_name[NAME] and "N = 1000" in by_name["simulation3"]
    assert cli.main(["plan", "--list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == list(trajrep.planning.PROBLEMS)
    assert all(r["N"] >= 2 and r["description"] for r in rows)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["plan", "nope"], ["NAME", "unknown planning problem 'nope'", "three_obstacles"]),
        (["plan", NAME, "--solver", "ipopt"], ["--solver", "interior-point"]),
        (["plan", NAME, "--samples", "1"], ["--samples"]),
        (["plan", NAME, "--list"], ["--list"]),
        (["plan", "--out", "x"], ["--out", "NAME"]),
        (["plan", NAME, "--gif", "."], ["--gif", "directory"]),
        (["plan", NAME, "--gif", "a.gif", "--frames", "1"], ["--frames", ">= 2"]),
        # The output paths: checked before the solve, not after it (the run lost).
        (["plan", NAME, "--gif", "out.txt"], ["--gif", "'out.txt' must end in .gif"]),
        (["plan", NAME, "--out", "{file}"], ["--out", "is a file, expected a directory"]),
        (["plan", NAME, "--out", "{file}/sub"], ["--out", "cannot write into", "/sub'"]),
        (["plan", NAME, "--json", "{file}/rec.json"], ["--json", "cannot write", "rec.json'"]),
        (["plan", NAME, "--gif", "{file}/a.gif"], ["--gif", "cannot write", "a.gif'"]),
        (["plan", "--list", "--json", "{file}/l.json"], ["--json", "somefile' is a file"]),
    ],
)
def test_usage_errors_exit_2(argv, words, capsys, tmp_path, monkeypatch):
    file = tmp_path / "somefile"  # a regular file: nothing can be created under it, by root too
    file.write_text("")
    argv = [a.format(file=file) for a in argv]
    monkeypatch.setattr(trajrep, "solve", lambda *a, **k: pytest.fail("the command solved"))
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err, captured.err
    assert captured.err.startswith("trajrep plan: error: ")
    for word in words:
        assert word in captured.err, (word, captured.err)
    assert captured.out == ""


def test_help_names_the_problems_solvers_and_fields():
    text = cli.build_parser().commands["plan"].format_help()
    for word in [*trajrep.planning.PROBLEMS, *cli.PLAN_SOLVERS, "max_violation", "--gif"]:
        assert word in text, word
    assert "plan" in cli.build_parser().format_help()


# --------------------------------------------------------------------------- the figures


def patches_with(fig, gid):
    return [p for ax in fig.axes for p in ax.patches if p.get_gid() == gid]


def lines_with(fig, gid):
    return [ln for ax in fig.axes for ln in ax.lines if ln.get_gid() == gid]


def test_path_figure_has_the_obstacles_vehicle_start_and_goal(solved):
    problem, sol = solved
    fig = plot.plot_plan_path(problem, sol, name=NAME)
    discs = patches_with(fig, "obstacle")
    assert len(discs) == 3  # three circles, each of its (inflated) radius
    for disc, ob in zip(discs, problem.constraints.obstacles, strict=True):
        assert disc.get_radius() == pytest.approx(float(ob.radius))
        np.testing.assert_allclose(disc.center, np.asarray(ob.center))
    assert patches_with(fig, "obstacle_margin") == []
    # With the car's radius as the inflation (as the CLI draws the ready-made problems):
    # each obstacle filled to its own radius 0.25, the constraint's disc dashed around it.
    inflated = plot.plot_plan_path(problem, sol, inflation=trajrep.planning.CAR_RADIUS)
    assert [d.get_radius() for d in patches_with(inflated, "obstacle")] == pytest.approx([0.25] * 3)
    margins = patches_with(inflated, "obstacle_margin")
    assert [d.get_radius() for d in margins] == pytest.approx([0.425] * 3)
    assert all(d.get_linestyle() == "--" for d in margins)
    cars = patches_with(fig, "footprint")
    assert 2 <= len(cars) <= plot.FOOTPRINTS
    assert all(c.get_radius() == trajrep.planning.CAR_RADIUS for c in cars)
    assert len(lines_with(fig, "heading")) == len(cars)  # a heading tick per footprint
    assert lines_with(fig, "state_bound") == []  # three_obstacles has no state bounds
    ax = fig.axes[0]
    labels = ax.get_legend().get_texts()
    assert {"start", "goal", "obstacles", "end"} <= {t.get_text() for t in labels}
    assert NAME in ax.get_title() and "converged" in ax.get_title()
    # The view holds the obstacles and the goal.
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < 0 < 3 < x1 and y0 < 0 < 3 < y1


def test_controls_figure_draws_the_bounds(solved):
    problem, sol = solved
    fig = plot.plot_plan_controls(problem, sol, name=NAME)
    assert len(fig.axes) == 2
    # 0 <= u1 <= 3 and |u2| <= 3: two dashed lines in each panel, at the bounds.
    for i, (ax, bounds) in enumerate(zip(fig.axes, ([0.0, 3.0], [-3.0, 3.0]), strict=True)):
        lines = [ln for ln in ax.lines if ln.get_gid() == "control_bound"]
        assert sorted(float(ln.get_ydata()[0]) for ln in lines) == bounds
        assert all(ln.get_linestyle() == "--" for ln in lines)
        assert ax.get_legend() is not None
        (control,) = [ln for ln in ax.lines if ln.get_label() == "resultant control"]
        np.testing.assert_allclose(control.get_ydata(), np.asarray(sol.controls)[:, i])
    assert set(plot.planning_figures(problem, sol)) == {"path", "controls"}


def made_up(problem, sol, states):
    """``sol`` with other states (a drawing, not a solve)."""
    return eqx.tree_at(lambda s: s.states, sol, jnp.asarray(states))


def test_state_bounds_and_a_box_are_drawn(solved):
    _, sol = solved
    park = trajrep.planning.parallel_park(N)
    line = np.linspace(np.asarray(park.q0), np.asarray(park.constraints.goal), N + 1)
    fig = plot.plot_plan_path(park, made_up(park, sol, line), name="parallel_park")
    bounds = lines_with(fig, "state_bound")
    assert len(bounds) == 4  # x in [-0.25, 0.25], y in [-0.001, 1.001]; the heading is free
    assert all(b.get_linestyle() == "--" for b in bounds)
    assert patches_with(fig, "obstacle") == []
    # A Box: its rectangle and the smooth boundary that is imposed, outside its corners.
    car = trajrep.systems.Unicycle()
    box = trajrep.Box(jnp.array([1.0, 0.5]), jnp.array([0.3, 0.2]))
    problem = eqx.tree_at(
        lambda p: p.constraints,
        park,
        trajrep.Constraints(car, obstacles=[box, trajrep.Circle(jnp.array([2.0, 2.0]), 0.3)]),
    )
    fig = plot.plot_plan_path(problem, made_up(problem, sol, line))
    rect, disc = patches_with(fig, "obstacle")
    assert (rect.get_width(), rect.get_height()) == pytest.approx((0.6, 0.4))
    np.testing.assert_allclose(rect.get_xy(), [0.7, 0.3])
    assert disc.get_radius() == pytest.approx(0.3)
    (edge,) = lines_with(fig, "obstacle_boundary")
    x, y = edge.get_xdata(), edge.get_ydata()
    assert x.max() > 1.3 and y.max() > 0.7  # around the rectangle
    assert lines_with(fig, "state_bound") == []
    # A vectorised Circle (a wall of k circles): one disc each.
    wall = trajrep.Circle(
        jnp.array([[1.0, 0.0], [1.0, 0.5], [1.0, 1.0]]), jnp.array([0.1, 0.2, 0.3])
    )
    problem = eqx.tree_at(lambda p: p.constraints, park, trajrep.Constraints(car, obstacles=[wall]))
    fig = plot.plot_plan_path(problem, made_up(problem, sol, line))
    assert [d.get_radius() for d in patches_with(fig, "obstacle")] == pytest.approx([0.1, 0.2, 0.3])


def test_a_failed_solve_is_titled_not_a_plan(solved):
    problem, sol = solved
    failed = eqx.tree_at(lambda s: s.status, sol, jnp.asarray(int(trajrep.Status.INFEASIBLE)))
    fig = plot.plot_plan_path(problem, failed)
    assert "infeasible: not a plan" in fig.axes[0].get_title()
    assert "objective" not in fig.axes[0].get_title()


def test_animation_frames(solved, tmp_path):
    problem, sol = solved
    anim = plot.animate_plan(problem, sol, frames=3)
    fig = anim._fig
    (car,) = patches_with(fig, "footprint")
    np.testing.assert_allclose(car.center, np.asarray(sol.states)[0, :2], atol=1e-12)
    anim._func(2)  # the last frame: the vehicle at the end of the path
    np.testing.assert_allclose(car.center, np.asarray(sol.states)[-1, :2], atol=1e-12)
    assert len(patches_with(fig, "obstacle")) == 3
    anim.save(tmp_path / "a.gif", writer="pillow")
    assert (tmp_path / "a.gif").read_bytes()[:6] == b"GIF89a"
    with pytest.raises(ValueError, match="frames"):
        plot.animate_plan(problem, sol, frames=1)


def test_a_failed_gif_or_figure_keeps_the_previous_file(solved, tmp_path, monkeypatch):
    from PIL import Image

    problem, sol = solved
    gif = tmp_path / "a.gif"
    plot.save_plan_gif(problem, sol, gif, frames=2)
    before = gif.read_bytes()
    assert before[:6] == b"GIF89a"

    def full_disk(self, fp, *args, **kwargs):  # Pillow writes part of the GIF, then fails
        with open(fp, "wb") as f:
            f.write(b"GIF89a, the first bytes")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Image.Image, "save", full_disk)
    with pytest.raises(OSError, match="No space left"):
        plot.save_plan_gif(problem, sol, gif, frames=2)
    assert gif.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.gif"]  # no temporary file left
    monkeypatch.undo()
    # The CLI's figures: one line naming --out and the file; the previous PNG intact.
    png = tmp_path / "fig.png"
    png.write_bytes(b"previous")
    fig = plot.plot_plan_path(problem, sol)

    def failing_savefig(f, **kwargs):
        f.write(b"\x89PNG part")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fig, "savefig", failing_savefig)
    with pytest.raises(
        cli.UsageError, match=r"argument --out: cannot write '.*fig.png': \[Errno 28\]"
    ):
        cli._save_png(fig, png, "--out")
    assert png.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "fig.png"]
