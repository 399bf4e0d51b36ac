"""Plots of a simulated run, named by content; ``FIGURES`` maps them to the thesis's figures.

One PNG per plot and follower (``<follower>_<plot>.png``) plus ``trajectories.png``; a plot
is skipped when the follower's controller does not produce what it shows (no network, no
extra control). Written with matplotlib's Agg backend (no screen needed).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from firmware_py.hil.run.results import FollowerTrace, SimRun, follower_errors, formation_cell, formation_figures

# plot -> the thesis figures it corresponds to (sections 5, 7, 8; 8.17-8.25 are the same
# plots of the U_EX = 0 ablation run)
FIGURES: dict[str, str] = {
    "pose": "5.1, 7.1, 8.1, 8.17, 8.18",
    "body_errors": "5.2, 7.2, 8.2, 8.19",
    "inertial_errors": "7.8, 8.3, 8.20",
    "torques": "5.3, 5.4 (last 25 %), 7.3, 8.8, 8.25",
    "control_parts": "8.4-8.7, 8.24 (optimal and extra control)",
    "trajectories": "5.5, 7.4, 8.9",
    "velocity": "5.6, 5.7, 7.5, 8.10, 8.21",
    "velocity_errors": "5.8, 7.6, 8.11, 8.22",
    "nn": "5.9, 8.12, 8.13, 8.15 (network output against the true function, weights)",
    "nn_inputs": "8.14 (the noisy network inputs)",
    "separation_bearing": "5.10, 7.7, 8.16, 8.23",
}


def bearing_about(bearing_rad: np.ndarray, setpoint_rad: float) -> np.ndarray:
    """The bearing drawn about its setpoint: the setpoint plus the wrapped error, so a follower
    held at 180 deg is a line near 180, not a jump between +180 and -180."""
    return setpoint_rad + (np.asarray(bearing_rad) - setpoint_rad + np.pi) % (2.0 * np.pi) - np.pi


def _figure(rows: int):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.4 * rows + 0.6), sharex=True, squeeze=False)
    return plt, fig, axes[:, 0]


def _save(plt, fig, path: Path, title: str) -> Path:
    fig.suptitle(textwrap.fill(title, 80), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def true_f(trace: FollowerTrace, t_s: np.ndarray, sim: SimRun) -> tuple[np.ndarray, np.ndarray]:
    """What the networks estimate, from the simulation's truth: f of (81) for section 5
    (A Z_FD + dZ_FD/dt + B), F1 and F2 of (111)-(112) for section 8."""
    p = sim.scenario.plant
    d, length = 0.5 * p.length_m, p.length_m
    v, phi = trace.array("speed_mps"), trace.array("steer_rad")
    v_fd, phi_fd = trace.array("v_fd_mps"), trace.array("phi_fd_rad")
    friction = (p.friction_rear_n + p.friction_front_n * np.cos(phi)
                + p.friction_lateral_n * np.abs(np.sin(phi))) / p.mass_kg
    dv_fd, dphi_fd = np.gradient(v_fd, t_s), np.gradient(phi_fd, t_s)
    if "F_hat_1" in trace.columns:
        return friction + dv_fd, dphi_fd
    a11 = -d * v * np.tan(phi) ** 2 / length ** 2
    return a11 * v_fd + dv_fd + friction, phi_fd / p.steer_tau_s + dphi_fd


def _lines(ax, t, series, ylabel):
    for label, values, style in series:
        ax.plot(t, values, style, label=label)
    ax.set_ylabel(ylabel)
    if len(series) > 1:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def write_plots(sim: SimRun, out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = sim.t_s
    written: list[Path] = []

    plt, fig, (ax,) = _figure(1)
    fig.set_size_inches(7, 7)
    for name, pos in sim.positions.items():
        ax.plot(pos[:, 0], pos[:, 1], label=name, lw=1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    written.append(_save(plt, fig, out / "trajectories.png", f"{sim.scenario.name}: trajectories"))

    for tr in sim.followers:
        tag = f"{sim.scenario.name} / {tr.name} ({tr.controller}, {tr.formation})"
        col, has = tr.array, tr.columns.__contains__

        def save(plot: str, title: str) -> None:
            written.append(_save(plt, fig, out / f"{tr.name}_{plot}.png", f"{tag}: {title} (thesis {FIGURES[plot]})"))

        plt, fig, axes = _figure(3)
        for ax, (key, label) in zip(axes, (("x", "x (m)"), ("y", "y (m)"), ("heading", "heading (rad)"))):
            unit = "_rad" if key == "heading" else "_m"
            _lines(ax, t, [("actual", col(key + unit), "-"), ("desired", col(key + "_d" + unit), "--")], label)
        axes[-1].set_xlabel("t (s)")
        save("pose", "actual and desired pose")

        plt, fig, axes = _figure(3)
        for ax, key, label in zip(axes, ("body_e1_m", "body_e2_m", "body_e3_rad"), ("e_F1 (m)", "e_F2 (m)", "e_F3 (rad)")):
            _lines(ax, t, [(label, col(key), "-")], label)
        axes[-1].set_xlabel("t (s)")
        save("body_errors", "body-frame errors")

        plt, fig, axes = _figure(3)
        for ax, (a, b, label) in zip(axes, (("x_d_m", "x_m", "x_FD - x_F (m)"), ("y_d_m", "y_m", "y_FD - y_F (m)"),
                                            ("heading_d_rad", "heading_rad", "theta_L - theta_F (rad)"))):
            diff = col(a) - col(b)
            if "heading" in a:
                diff = np.angle(np.exp(1j * diff))
            _lines(ax, t, [(label, diff, "-")], label)
        axes[-1].set_xlabel("t (s)")
        save("inertial_errors", "errors in inertial coordinates (51)")

        plt, fig, axes = _figure(2)
        _lines(axes[0], t, [("applied", col("tau_n_m"), "-")], "drive torque (N m)")
        _lines(axes[1], t, [("applied", col("steer_cmd_rad"), "-")], "steering command u (rad)")
        axes[-1].set_xlabel("t (s)")
        save("torques", "drive torque and steering command, after the limits")

        if has("u_ex_tau_n_m"):
            plt, fig, axes = _figure(2)
            _lines(axes[0], t, [("U_OPT", col("u_opt_tau_n_m"), "-"), ("U_EX", col("u_ex_tau_n_m"), "--")], "drive torque (N m)")
            _lines(axes[1], t, [("U_OPT", col("u_opt_steer_rad"), "-"), ("U_EX", col("u_ex_steer_rad"), "--")], "steering (rad)")
            axes[-1].set_xlabel("t (s)")
            save("control_parts", "optimal and extra control, before the limits")

        plt, fig, axes = _figure(2)
        v_series = [("v_F", col("speed_mps"), "-")]
        w_series = [("w_F", col("yaw_rate_radps"), "-")]
        if has("v_fd_mps"):
            v_series.append(("v_FD", col("v_fd_mps"), "--"))
            w_series.append(("w_FD", col("w_fd_radps"), "--"))
        _lines(axes[0], t, v_series, "speed (m/s)")
        _lines(axes[1], t, w_series, "yaw rate (rad/s)")
        axes[-1].set_xlabel("t (s)")
        save("velocity", "velocity profile")

        if has("e_v_mps"):
            plt, fig, axes = _figure(2)
            _lines(axes[0], t, [("e_vF", col("e_v_mps"), "-")], "e_vF (m/s)")
            _lines(axes[1], t, [("e_phiF", col("e_phi_rad"), "-")], "e_phiF (rad)")
            axes[-1].set_xlabel("t (s)")
            save("velocity_errors", "velocity and steering-angle errors")

        if has("f_hat_1") or has("F_hat_1"):
            f1, f2 = true_f(tr, t, sim)
            hat = "F_hat_" if has("F_hat_1") else "f_hat_"
            norms = [("||W1||", col("w1_norm"), "-"), ("||W2||", col("w2_norm"), "--")] if has("w1_norm") \
                else [("||W||", col("w_norm"), "-")]
            plt, fig, axes = _figure(4)
            _lines(axes[0], t, [("truth", f1, "-"), ("network", col(hat + "1"), "--")], "F1 / f1 (m/s^2)")
            _lines(axes[1], t, [("truth", f2, "-"), ("network", col(hat + "2"), "--")], "F2 / f2 (rad/s)")
            _lines(axes[2], t, [("1", f1 - col(hat + "1"), "-"), ("2", f2 - col(hat + "2"), "--")], "truth - network")
            _lines(axes[3], t, norms, "weight norm")
            axes[-1].set_xlabel("t (s)")
            save("nn", "network outputs against the true functions, approximation error, weights")

        if has("nn_input_0"):
            plt, fig, axes = _figure(2)
            tail = slice(int(0.9 * t.size), t.size)
            _lines(axes[0], t[tail], [("e_F1", col("nn_input_0")[tail], "-"), ("e_F2", col("nn_input_1")[tail], "--")], "m")
            _lines(axes[1], t[tail], [("v_FD", col("nn_input_4")[tail], "-"), ("L_LF", col("nn_input_5")[tail], "--")], "m/s, m")
            axes[-1].set_xlabel("t (s)")
            save("nn_inputs", "network inputs with their noise, last 10 %")

        sep_err, bearing_err = follower_errors(tr)
        plt, fig, axes = _figure(2)
        _lines(axes[0], t, [("L_LF", col("separation_m"), "-"),
                            ("L_LFD", np.full(t.size, tr.setpoint.separation_m), "k--")], "separation (m)")
        _lines(axes[1], t, [("psi_LF", np.degrees(bearing_about(col("bearing_rad"), tr.setpoint.bearing_rad)), "-"),
                            ("psi_LFD", np.full(t.size, np.degrees(tr.setpoint.bearing_rad)), "k--")], "bearing (deg)")
        axes[-1].set_xlabel("t (s)")
        figures = formation_figures(t, sep_err, bearing_err)
        settled = (f"settled at {figures['settling_time_s']:.1f} s" if figures["converged"] else "not settled")
        save("separation_bearing", f"separation and bearing; {settled}, RMS {formation_cell(figures, 2)}")
    return written
