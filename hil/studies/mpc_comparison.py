"""The thesis laws against the constrained MPC, criterion by criterion, from the records of
the other results (``python -m firmware_py results mpc-comparison``): accuracy in truth mode on
either plant, the transient, the torque spent, robustness (the campaign, the honest-world
margins, the delay a law holds, the slowest steering it holds) and CPU. Each row names the
thesis laws that do better than ``mpc`` on it, so every claim either way is a number.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from typing import Any

THESIS_LAWS = ("backstepping_nn", "sdre", "sdre_nn", "lyapunov_nn")
COMPARED = (*THESIS_LAWS, "mpc")
HOLD_M = 0.1          # a limit is held when the worst follower's last-quarter RMS stays within 10 cm


def _truth_cells(records: list[dict[str, Any]], plant: str) -> dict[str, list[dict[str, Any]]]:
    """Per controller, its cells on ``plant``, only where every compared law has one."""
    cells: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for r in records:
        if r["column"] in COMPARED and r["scenario"].endswith(f"({plant})") and "refused" not in r:
            cells.setdefault((r["scenario"], r["name"]), {})[r["column"]] = r
    common = [c for c in cells.values() if all(k in c for k in COMPARED)]
    return {k: [c[k] for c in common] for k in COMPARED}


def _sep(r: dict[str, Any]) -> float:
    """The settled-window separation RMS; infinite for a follower lost or not settled."""
    sep = r.get("separation_error_rms_settled_m")
    return math.inf if r.get("aborted") or sep is None else sep


def rows(data: dict[str, Any]) -> list[tuple[str, str, dict[str, float], Callable[[float], str]]]:
    """(criterion, better-is, value per controller, format) for every criterion whose record exists."""
    out: list[tuple[str, str, dict[str, float], Callable[[float], str]]] = []

    def mm(x: float) -> str:
        return "lost or not settled" if not math.isfinite(x) else f"{1000 * x:.2f} mm"

    if "truth" in data:
        records = data["truth"]["compare"]["records"]
        for plant, label in (("thesis", "design-model plant"), ("single_track", "single-track plant (tire slip)")):
            cells = _truth_cells(records, plant)
            if not cells["mpc"]:
                continue
            out.append((f"accuracy, truth mode, {label}: median separation RMS over {len(cells['mpc'])} followers",
                        "lower", {k: statistics.median(_sep(r) for r in v) for k, v in cells.items()}, mm))
            out.append((f"accuracy, {label}: worst separation RMS", "lower",
                        {k: max(_sep(r) for r in v) for k, v in cells.items()}, mm))
        cells = _truth_cells(records, "thesis")
        if cells["mpc"]:
            out.append(("transient, design-model plant: median time to settle (5 cm, 1°)", "lower",
                        {k: statistics.median(r["settling_time_s"] if r["converged"] and r["settling_time_s"] is not None
                                              else math.inf for r in v) for k, v in cells.items()},
                        lambda x: "not settled" if not math.isfinite(x) else f"{x:.1f} s"))
            out.append(("torque spent, design-model plant: median peak drive torque", "lower",
                        {k: statistics.median(r["drive_torque_max_abs_n_m"] for r in v) for k, v in cells.items()},
                        lambda x: f"{x:.1f} N m"))
    if "campaign" in data:
        for key, label in (("commissioned", "commissioned"), ("untold", "shipped configuration")):
            if key in data["campaign"]:
                summary = {t["controller"]: t["success_rate"] for t in data["campaign"][key]["summary"]}
                if all(k in summary for k in COMPARED):
                    out.append((f"robustness to mismatch: campaign success, {label}", "higher",
                                {k: summary[k] for k in COMPARED}, lambda x: f"{100 * x:.0f} %"))
    if "margins" in data:
        rs = data["margins"]["rows"]
        conditions = sorted({r["condition"] for r in rs})
        if all(any(r["controller"] == k for r in rs) for k in COMPARED):
            out.append((f"honest-world margins met (of {len(conditions)}: delay, radio, jitter, stalls)", "higher",
                        {k: float(sum(r["meets"] for r in rs if r["controller"] == k)) for k in COMPARED},
                        lambda x: f"{x:.0f}"))
    if "delay-margin" in data:
        for mode, label in (("configured", "not told"), ("told", "told"), ("identified", "identified"),
                            ("commissioned", "commissioned")):
            rs = data["delay-margin"].get(mode)
            if not rs or not all(any(r["controller"] == k for r in rs) for k in COMPARED):
                continue
            held = {}
            for k in COMPARED:
                mine = sorted((r for r in rs if r["controller"] == k), key=lambda r: r["delay_s"])
                best = -1.0
                for r in mine:
                    if not r["holds"]:
                        break
                    best = r["delay_s"]
                held[k] = best
            out.append((f"actuation delay held (both followers settled), {label}", "higher", held,
                        lambda x: "none" if x < 0 else f"{1000 * x:.0f} ms"))
    if "limits-sweep" in data:
        for kind, label, unit in (("slew_radps", "slowest steering slew", "rad/s"),
                                  ("steer_limit_rad", "smallest steering angle limit", "rad")):
            rs = [r for r in data["limits-sweep"]["sweep"]["rows"] if r["limit"] == kind]
            if not rs or not all(k in rs[0] for k in COMPARED):
                continue
            tightest = {}
            for k in COMPARED:
                best = math.inf
                for v in sorted({r["value"] for r in rs}, reverse=True):
                    at = [r[k] for r in rs if r["value"] == v]
                    if any(c["lost"] or c["separation_rms_last_quarter_mm"] > 1000 * HOLD_M for c in at):
                        break
                    best = v
                tightest[k] = best
            out.append((f"{label} held (every sweep scenario within 10 cm RMS over the last quarter)", "lower", tightest,
                        lambda x, unit=unit: "none" if not math.isfinite(x) else f"{x:g} {unit}"))
    if "bench-runtime" in data:
        ctl = data["bench-runtime"]["bench"]["controllers"]
        if all(k in ctl for k in COMPARED):
            out.append(("CPU: control task p99 per period (on-board, `bench runtime`)", "lower",
                        {k: max(f["control_us_p99"] for f in ctl[k]["followers"]) for k in COMPARED},
                        lambda x: f"{x / 1000:.2f} ms"))
    return out


def markdown(data: dict[str, Any]) -> str:
    lines = ["| criterion | " + " | ".join(f"`{k}`" for k in COMPARED) + " | thesis laws better than `mpc` |",
             "|---|" + "---:|" * len(COMPARED) + "---|"]
    for label, better, values, fmt in rows(data):
        sign = -1.0 if better == "higher" else 1.0
        best = min(sign * v for v in values.values())
        cells = [f"**{fmt(v)}**" if sign * v == best else fmt(v) for v in values.values()]
        winners = [k for k in THESIS_LAWS if sign * values[k] < sign * values["mpc"]]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {', '.join(winners) or 'none'} |")
    return "\n".join(lines) + "\n\nBold: the best of the row."
