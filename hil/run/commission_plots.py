"""Plots of a commissioning drive from its report and record (``commission --plots REPORT``;
``sim --commission --report DIR`` draws them for every robot): where the robot drove, its
speed against the GPS's, and each steering phase's angle (from the gyro and the speed) against
what the fitted model gives. Needs matplotlib (the HIL extra): a base station's tool, not the
robot's."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from firmware_py.estimator.commissioning_fit import steering_prediction


def _value(report: dict, key: str) -> float | None:
    e = report.get("estimates", {}).get(key) or {}
    return e.get("value") if e.get("refused") is None else None


def write_plots(report_path: str | Path, out_dir: str | Path) -> list[Path]:
    """The drive's plots into ``out_dir`` (``ROBOT-commissioning-*.png``); the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    report_path = Path(report_path)
    report = json.loads(report_path.read_text())
    record_path = Path(report.get("files", {}).get("record") or report_path.with_name(
        report_path.name.replace("-report.json", "-record.npz")))
    with np.load(record_path) as z:
        ticks, imu, fixes = z["ticks"], z["imu"], z["fixes"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = report.get("robot", "robot")
    t0 = ticks[0, 0]
    t = (ticks[:, 0] - t0) * 1e-6
    phases = [(p, (s - t0) * 1e-6) for p, s in report.get("phases_t_us", [])]
    written = []

    def shade(ax):
        for i, (phase, start) in enumerate(phases):
            end = phases[i + 1][1] if i + 1 < len(phases) else t[-1]
            if i % 2:
                ax.axvspan(start, end, color="0.93", lw=0)
            ax.text(start, 1.0, f" {phase}", transform=ax.get_xaxis_transform(), va="top", fontsize=7)

    def save(fig, what: str, title: str) -> None:
        fig.suptitle(f"{name}: {title}", fontsize=10)
        fig.tight_layout()
        path = out / f"{name}-commissioning-{what}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(ticks[:, 4], ticks[:, 5], lw=0.8, label="estimate")
    if fixes.size:
        ax.plot(fixes[:, 1], fixes[:, 2], ".", ms=1.5, label="GPS fixes")
    area = report.get("area")
    if area:
        a = np.linspace(0.0, 2.0 * math.pi, 200)
        ax.plot(area["x_m"] + area["radius_m"] * np.cos(a), area["y_m"] + area["radius_m"] * np.sin(a), "k--", lw=0.8,
                label="area")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=8)
    save(fig, "track", f"the drive ({report.get('outcome')})")

    fig, ax = plt.subplots(figsize=(9, 3.5))
    shade(ax)
    ax.plot(t, ticks[:, 7], lw=0.8, label="speed estimate")
    if fixes.size:
        ax.plot((fixes[:, 0] - t0) * 1e-6, fixes[:, 3], ".", ms=1.5, label="GPS speed")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m/s")
    ax.legend(fontsize=8)
    save(fig, "speed", "speed")

    length = report.get("configured", {}).get("length_m")
    bias = (report.get("derived") or {}).get("gyro_bias_radps") or 0.0
    if length:
        w = np.interp(ticks[:, 0], imu[:, 0], imu[:, 1]) - bias
        v = ticks[:, 7]
        fig, axes = plt.subplots(2, 1, figsize=(9, 6))
        for ax, (phase, prefix) in zip(axes, (("low", ""), ("cruise", "cruise_"))):
            span = [(s, phases[i + 1][1] if i + 1 < len(phases) else t[-1]) for i, (p, s) in enumerate(phases)
                    if p == phase]
            if not span:
                continue
            sel = (t >= span[0][0]) & (t < span[0][1]) & (np.abs(v) > 0.3)
            ax.plot(t[sel], np.degrees(np.arctan(w[sel] * length / v[sel])), lw=0.8, label="from the gyro and the speed")
            ax.plot(t[sel], np.degrees(ticks[sel, 3]), lw=0.6, alpha=0.6, label="commanded")
            gain, tau, latency = (_value(report, prefix + k) for k in ("steer_gain", "steer_tau_s", "actuation_latency_s"))
            trim = _value(report, "steer_trim_rad") or 0.0
            if None not in (gain, tau, latency):
                model = steering_prediction(t[sel], ticks[sel, 3], gain, trim, tau, latency)
                ax.plot(t[sel], np.degrees(model), "--", lw=0.8,
                        label=f"model: gain {gain:.3f}, tau {tau:.3f} s, latency {1000 * latency:.0f} ms")
            ax.set_ylabel(f"{phase}: steering (deg)")
            ax.legend(fontsize=7)
        axes[-1].set_xlabel("t (s)")
        save(fig, "steering", "steering: the wheels' angle against the fitted model")
    return written
