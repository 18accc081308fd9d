from pathlib import Path

import matplotlib
import numpy as np
import pytest

from mpc_casadi.delphin2.paper_study import (
    StudyConfig,
    StudyResult,
    check_claims,
    claims_summary,
    reached_target,
    write_outputs,
)
from mpc_casadi.sim.closed_loop import ClosedLoopResult
from mpc_casadi.sim.plotting import (
    LIMIT_STYLE,
    SETPOINT_STYLE,
    plot_step_response,
    plot_sweep,
    step_response_figure,
    sweep_figure,
)

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def synthetic_run(n=200):
    t = 0.1 * np.arange(n)
    depth = 1.0 - np.exp(-t / 3.0) * np.cos(t / 2.0)
    y = np.column_stack([depth, 0.01 * np.sin(t)])
    u = np.column_stack([0.7 + 9.3 * np.exp(-(((t - 3) / 2) ** 2)), np.full(n, 2.0)])
    du = np.vstack([u[:1] - 0.7, np.diff(u, axis=0)])
    lim = {
        "u_min": np.array([0.7, 0.7]),
        "u_max": np.array([10.0, 10.0]),
        "du_min": np.array([-2.0, -2.0]),
        "du_max": np.array([2.0, 2.0]),
    }
    return ClosedLoopResult(
        t=t,
        y_true=y,
        y_meas=y + 0.01,
        r=np.tile([1.0, 0.0], (n, 1)),
        u=u,
        du=du,
        du_solver=du,
        x_plant=np.zeros((n, 6)),
        iterations=np.zeros(n, dtype=int),
        statuses=["solved"] * n,
        sources=["qp"] * n,
        step_time=np.zeros(n),
        solve_time=np.zeros(n),
        limits=lim,
    )


def legend_labels(ax):
    leg = ax.get_legend()
    return [] if leg is None else [t.get_text() for t in leg.get_texts()]


def test_step_response_limits_are_labelled_distinct_and_visible(tmp_path):
    run = synthetic_run()
    fig = step_response_figure(run, title="test")
    try:
        axes = fig.axes
        u_ax, du_ax = axes[2], axes[3]
        assert "limits (min, max)" in legend_labels(u_ax)
        assert "rate limits (min, max)" in legend_labels(du_ax)
        assert {"Δ front", "Δ rear"} <= set(legend_labels(du_ax))
        assert "[N/step]" in du_ax.get_ylabel() and "[N]" in u_ax.get_ylabel()
        limit = next(ln for ln in u_ax.get_lines() if ln.get_label() == "limits (min, max)")
        setpoint = next(ln for ln in axes[0].get_lines() if ln.get_label() == "set-point")
        assert limit.get_linestyle() != setpoint.get_linestyle()
        assert limit.get_color() != setpoint.get_color()
        assert limit.get_linestyle() == "-." and setpoint.get_linestyle() == "--"
        lo, hi = u_ax.get_ylim()  # the 10 N limit and the 0.7 N limit inside the frame
        assert hi > 10.0 + 0.05 * (10.0 - 0.7) and lo < 0.7 - 0.05 * (10.0 - 0.7)
        lo, hi = du_ax.get_ylim()
        assert hi > 2.0 and lo < -2.0
    finally:
        plt.close(fig)
    path = plot_step_response(run, tmp_path / "fig2.png")
    assert path.stat().st_size > 10_000
    assert SETPOINT_STYLE["ls"] != LIMIT_STYLE["ls"]


def row(Np, r, stable, overshoot, settling=None, pitch=0.0, depth=1.0, measured=None):
    return {
        "preset": "paper",
        "Np": Np,
        "du_weight": r,
        "stable": stable,
        "overshoot_pct": overshoot,
        "overshoot_measured_pct": overshoot if measured is None else measured,
        "settling_s": settling,
        "final_pitch_deg": pitch,
        "final_depth_m": depth,
    }


def sweep_rows():
    return [
        row(25, 1.0, False, 120.0),
        row(25, 10.0, False, 0.0, depth=0.4),  # never got to the target
        row(50, 1.0, True, 8.0, 15.0),
        row(50, 10.0, True, 12.0, 25.0),  # overshoot crosses 10 % between these
    ]


def test_not_reached_runs_are_marked_not_plotted_at_zero():
    fig = sweep_figure(
        sweep_rows(),
        "du_weight",
        "overshoot_pct",
        "Np",
        ylabel="overshoot [%]",
        reached=reached_target,
        not_reached_label="did not reach 1 m",
    )
    try:
        ax = fig.axes[0]
        labels = legend_labels(ax)
        assert "did not reach 1 m" in labels
        assert "unstable (never settled in ±10 %)" in labels
        line25 = next(ln for ln in ax.get_lines() if ln.get_label() == "Np = 25")
        ys = np.asarray(line25.get_ydata(), dtype=float)
        assert ys[0] == 120.0 and np.isnan(ys[1])  # no point at 0 %
        hollow = [
            ln
            for ln in ax.get_lines()
            if ln.get_markerfacecolor() == "none" and ln.get_marker() == "o" and len(ln.get_xdata())
        ]
        assert len(hollow) == 1 and list(hollow[0].get_xdata()) == [10.0]
        assert hollow[0].get_ydata()[0] < ax.get_yticks().min()  # below every value tick
    finally:
        plt.close(fig)


def test_without_reached_the_zero_is_drawn():
    """The anchor: without ``reached`` the old behaviour (the value as it is) stays."""
    fig = sweep_figure(sweep_rows(), "du_weight", "overshoot_pct", "Np", ylabel="overshoot [%]")
    try:
        ax = fig.axes[0]
        line25 = next(ln for ln in ax.get_lines() if ln.get_label() == "Np = 25")
        assert list(line25.get_ydata()) == [120.0, 0.0]
        assert not any("did not reach" in s for s in legend_labels(ax))
    finally:
        plt.close(fig)


def test_only_stable_has_no_legend_entry_without_data_and_marks_band_jumps():
    fig = sweep_figure(
        sweep_rows(),
        "du_weight",
        "settling_s",
        "Np",
        ylabel="settling [s]",
        only_stable=True,
        straddle_key="overshoot_pct",
        straddle_level=10.0,
        straddle_label="first overshoot crosses 10 %",
    )
    try:
        ax = fig.axes[0]
        labels = legend_labels(ax)
        assert "Np = 25" not in labels and "Np = 50" in labels
        assert "first overshoot crosses 10 %" in labels
        assert any("not shown: Np = 25 (no stable run)" in t.get_text() for t in fig.texts)
        diamonds = [ln for ln in ax.get_lines() if ln.get_marker() == "D" and len(ln.get_xdata())]
        assert len(diamonds) == 1
        assert diamonds[0].get_xdata()[0] == pytest.approx(np.sqrt(10.0))  # log-midpoint
    finally:
        plt.close(fig)


def test_group_colours_are_the_same_in_every_figure():
    rows = sweep_rows()
    a = sweep_figure(rows, "du_weight", "overshoot_pct", "Np", ylabel="y")
    b = sweep_figure(rows, "du_weight", "settling_s", "Np", ylabel="y", only_stable=True)
    try:

        def colour(fig):
            return next(
                ln.get_color() for ln in fig.axes[0].get_lines() if ln.get_label() == "Np = 50"
            )

        assert colour(a) == colour(b)
    finally:
        plt.close(a)
        plt.close(b)


def test_plot_sweep_and_write_outputs_write_files(tmp_path):
    path = plot_sweep(
        sweep_rows(), "du_weight", "overshoot_pct", "Np", tmp_path / "s.png", ylabel="y"
    )
    assert path.stat().st_size > 5_000
    files = write_outputs(StudyResult(sweep_rows(), None), StudyConfig.quick(), tmp_path / "out")
    for key in ("csv", "json", "fig3", "fig4", "fig5"):
        assert Path(files[key]).stat().st_size > 0
    assert "fig2" not in files


def test_reached_target():
    assert reached_target(row(25, 1.0, False, 120.0))
    assert reached_target(row(50, 1.0, True, 0.0, 20.0))  # settled from below, no overshoot
    assert not reached_target(row(25, 10.0, False, 0.0))


# -- claim verdicts on synthetic rows ------------------------------------------------------------
def paper_like_rows():
    """A sweep shaped as the paper reports it: every claim holds."""
    rows = []
    weights = (0.5, 1.0, 2.0, 4.0)
    for r in weights:
        rows.append(row(25, r, False, 130.0))
        rows.append(row(50, r, r <= 1.0, 5.0, 12.0 + r, pitch=0.8))
        rows.append(row(75, r, True, 4.0, 15.0 + r, pitch=1.5))
        rows.append(row(100, r, True, 5.5, 18.0 + r, pitch=2.5))
    rows[1]["overshoot_measured_pct"] = 7.6  # Np = 50, r = 0.5 is the Fig. 2 case below
    rows[1]["overshoot_pct"] = 2.0
    return rows


def verdicts(rows, fig2=(50, 0.5)):
    return {c.claim.split(":")[0].split(" (")[0]: c.verdict for c in check_claims(rows, fig2)}


def test_claims_hold_on_paper_like_rows():
    v = verdicts(paper_like_rows())
    assert set(v.values()) == {"holds"}, v
    assert len(v) == 8


def test_claims_fail_on_contrary_rows():
    rows = []
    for r in (0.5, 1.0, 2.0, 4.0):
        rows.append(row(25, r, True, 3.0, 40.0))  # Np = 25 stable (and slowest)
        rows.append(row(50, r, True, 30.0, 30.0 - r, pitch=0.01))  # stable everywhere
        rows.append(row(75, r, r < 1.0, 40.0, 20.0, pitch=0.0))  # narrow
        rows.append(row(100, r, False, 50.0))
    rows[1]["overshoot_measured_pct"] = 29.0  # noise did not inflate it
    v = verdicts(rows)
    assert v["Np = 25"] == "does not hold"
    assert v["Np = 50 is stable only in a narrow R̄ band"] == "does not hold"
    assert v["Np = 75 and 100 are stable over a wide R̄ band"] == "does not hold"
    assert v["stable runs overshoot ≈ 5 %"] == "does not hold"
    assert v["shorter Np settles faster"] == "does not hold"
    assert v["the pitch never converges to 0°"] == "does not hold"
    assert v["the measured overshoot"] == "does not hold"


def test_partial_verdicts():
    rows = paper_like_rows()
    for r_ in rows:
        if r_["Np"] == 100 and r_["du_weight"] >= 2.0:
            r_["settling_s"] = 10.0  # faster than Np = 75 at the two larger weights
        if r_["Np"] == 75 and r_["du_weight"] <= 1.0:
            r_["overshoot_pct"] = 20.0
    rows[1]["overshoot_measured_pct"] = 2.5  # inflated, but not "much"
    v = verdicts(rows)
    assert v["shorter Np settles faster"] == "partly"
    assert v["stable runs overshoot ≈ 5 %"] == "partly"  # 8 of 10 below 10 %
    assert v["the measured overshoot"] == "partly"


def test_claims_summary_prints_verdicts_and_numbers():
    text = claims_summary(paper_like_rows(), fig2=(50, 0.5))
    assert "Np =  50: stable 2/4 (du_weight ∈ [0.5, 1])" in text
    assert "[holds] Np = 25: no R̄ gives a stable controller" in text
    assert "measured: stable 0/4; the others overshoot 130–130 %" in text
    assert "2.0 % on the true depth, 7.6 % on the noisy measurement" in text
