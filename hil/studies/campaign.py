"""Robustness campaigns: ``python -m firmware_py campaign CAMPAIGN.toml``.

A campaign file names a base scenario, the controllers to compare, and what to vary, either
as a Monte Carlo (``runs`` samples, each drawn once from the campaign's seed and flown by
every controller: a paired comparison) or as a grid (every combination of the listed
values). Varied quantities change the *simulated* robot and world; the robots keep their
configuration (the shipped defaults or the base's ``[robot]``) and their gains.

    name = "robustness"
    seed = 7
    base = "../scenarios/thesis-sec5.toml"      # relative to this file
    controllers = ["backstepping_nn", "sdre", "sdre_nn", "lyapunov_nn", "offset_p"]
    runs = 40                                   # Monte Carlo samples
    duration_s = 60.0                           # optional: override the base's duration
    [success]                                   # what counts as a successful run
    separation_rms_m = 0.05
    bearing_rms_deg = 1.0
    [vary]
    friction_scale = { uniform = [0.5, 3.0] }   # or { grid = [0.5, 1.0, 3.0] }
    ...

Variables: ``plant_model`` (the plant's structure, ``[plant] model``: ``{ choice = ["thesis",
"single_track"] }`` draws one per sample, ``{ grid = [...] }`` takes each), ``friction_scale``,
``mass_scale``, ``steer_tau_s`` (the nominal plant every robot's body is drawn about: a site's
floor, the fleet's build), ``noise_fraction`` (truth-mode bases: the thesis's network-input
noise), ``radio_latency_s``, ``radio_loss_fraction``, ``initial_along_m``, ``initial_across_m``,
``initial_heading_rad``, and for full-stack bases (``[sensors] mode = "emulated"``: every
robot's whole runtime, so the radio and timing act on what the robots really see)
``tick_jitter_s`` (every follower's tasks late by an exponential draw of that mean: a
``tick_jitter`` fault for the whole run).

How each robot differs from the others is the campaign's ``[fleet]`` (the scenario table of the
same name, ``firmware_py.hil.world.bodies``: mass, resistance, servo, actuation delay, wheels,
GPS latency, each robot drawn within the ranges): every sample's robots are drawn afresh (the
sample's seed). ``commission = true``: every sample's robots are commissioned in their world
before they fly (``firmware_py.hil.run.commission``: once per sample, whatever the controller;
``--untold`` flies them on their shipped configuration instead).

Execution: jobs (sample x controller) run in a local process pool (all cores, progress bar),
or, given ``--scheduler tcp://host:port``, on a Dask distributed cluster, unchanged. Every
draw comes from the seed and every run is deterministic, so the rows are identical whatever
ran them and in whatever order they finished.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

from firmware_py.controllers import FORMATION_CONTROLLERS
from firmware_py.kernel.tables import TableError, name_field, parse, pop_table, positive, ranged
from firmware_py.hil import scenario as scenario_mod
from firmware_py.hil.run import results, sim
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.bodies import FleetSpread
from firmware_py.hil.world.radio import RadioSpec

VARIABLES: tuple[str, ...] = ("plant_model", "friction_scale", "mass_scale", "steer_tau_s", "noise_fraction", "radio_latency_s",
                              "radio_loss_fraction", "initial_along_m", "initial_across_m", "initial_heading_rad",
                              "tick_jitter_s")
FULL_STACK_ONLY = ("tick_jitter_s",)                          # it acts on the robots' runtimes
TRUTH_ONLY = ("noise_fraction",)                              # the truth-mode networks' input noise
CATEGORICAL = ("plant_model",)                                # named choices, not numbers


class CampaignError(TableError):
    """A campaign file that cannot be run; the message names the file and the key."""


@dataclass(frozen=True)
class Variation:
    uniform: tuple[float, float] | None = None
    grid: tuple[float, ...] | None = None
    choice: tuple[str, ...] | None = None      # a categorical variable's Monte Carlo draw


@dataclass(frozen=True)
class _Categorical:
    grid: tuple[str, ...] | None = None
    choice: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Success:
    separation_rms_m: float = positive(0.05)
    bearing_rms_deg: float = positive(1.0)


@dataclass(frozen=True)
class _Top:
    name: str = name_field()
    base: str
    controllers: tuple[str, ...]
    seed: int = 1
    runs: int = ranged(20, 1, 100_000)
    duration_s: float | None = positive(None, 86400.0)
    commission: bool = False


@dataclass(frozen=True)
class Campaign:
    name: str
    base: scenario_mod.Scenario
    controllers: tuple[str, ...]
    seed: int
    mode: Literal["monte_carlo", "grid"]
    samples: tuple[dict[str, Any], ...]
    success: Success
    source: str
    commission: bool = False                 # every sample's robots commissioned before they fly

    def jobs(self) -> list[tuple[int, int, str, dict[str, Any]]]:
        """(job index, sample index, controller, sample) in a fixed order."""
        out = []
        for i, sample in enumerate(self.samples):
            for ctrl in self.controllers:
                out.append((len(out), i, ctrl, sample))
        return out


def load(path: str | Path, max_samples: int | None = None, robot: Sequence[str] = ()) -> Campaign:
    """The campaign of a file; ``max_samples`` keeps only its first samples (the same draws);
    ``robot``: ``TABLE.KEY=VALUE`` settings of every robot's configuration over the base's
    ``[robot]`` tables (a TOML value: ``vehicle.identify_actuation=true``)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CampaignError(f"{path}: no such campaign file") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from None
    try:
        camp = from_dict(raw, path)
    except CampaignError:
        raise
    except TableError as exc:
        raise CampaignError(str(exc)) from None
    if robot:
        camp = dataclasses.replace(camp, base=_with_robot_settings(camp.base, robot, str(path)))
    return camp if max_samples is None else dataclasses.replace(camp, samples=camp.samples[:max_samples])


def _with_robot_settings(base: scenario_mod.Scenario, settings: Sequence[str], src: str) -> scenario_mod.Scenario:
    tables = {k: dict(v) for k, v in base.robot.tables.items()}
    for item in settings:
        key, eq, value = item.partition("=")
        table, dot, name = key.strip().partition(".")
        if not (eq and dot and table and name):
            raise CampaignError(f"--robot {item!r}: expected TABLE.KEY=VALUE, e.g. vehicle.identify_actuation=true")
        try:
            tables.setdefault(table, {})[name] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise CampaignError(f"--robot {item!r}: {value.strip()!r} is not a TOML value") from None
    try:
        return dataclasses.replace(base, robot=scenario_mod.robot_tables(tables, f"{src} --robot"))
    except TableError as exc:
        raise CampaignError(str(exc)) from None


def from_dict(raw: dict[str, Any], path: Path) -> Campaign:
    table = dict(raw)
    src = str(path)
    vary_t = pop_table(table, "vary", src)
    fleet_t = pop_table(table, "fleet", src)
    success = parse(Success, pop_table(table, "success", src), f"{src} [success]")
    top = parse(_Top, table, src)
    for ctrl in top.controllers:
        if ctrl not in FORMATION_CONTROLLERS:
            raise CampaignError(f"{src} controllers: unknown {ctrl!r}; expected {', '.join(sorted(FORMATION_CONTROLLERS))}")
    if not top.controllers:
        raise CampaignError(f"{src} controllers: name at least one")
    base = scenario_mod.load((path.parent / top.base).resolve())
    if top.duration_s is not None:
        base = dataclasses.replace(base, duration_s=top.duration_s)
    if fleet_t:
        fleet = parse(FleetSpread, fleet_t, f"{src} [fleet]")
        base = dataclasses.replace(base, fleet=fleet)
    if top.commission and base.sensors.mode != "emulated":
        raise CampaignError(f"{src} commission: commissioning drives each robot's runtime: the base must be a "
                            f"full-stack scenario ([sensors] mode = \"emulated\")")
    variations: dict[str, Variation] = {}
    for name, spec in vary_t.items():
        if name not in VARIABLES:
            raise CampaignError(f"{src} [vary] {name!r}: unknown; expected one of {', '.join(VARIABLES)}")
        if not isinstance(spec, dict):
            raise CampaignError(f"{src} [vary] {name}: expected {{ uniform = [lo, hi] }} or {{ grid = [...] }}")
        emulated = base.sensors.mode == "emulated"
        if name in FULL_STACK_ONLY and not emulated:
            raise CampaignError(f"{src} [vary] {name}: acts on the robots' runtimes: the base must be a full-stack "
                                f"scenario ([sensors] mode = \"emulated\")")
        if name in TRUTH_ONLY and emulated:
            raise CampaignError(f"{src} [vary] {name}: the truth-mode networks' input noise: it does not act on a "
                                f"full-stack base (its sensors' noise is the emulators')")
        if name in CATEGORICAL:
            c = parse(_Categorical, spec, f"{src} [vary] {name}")
            if (c.grid is None) == (c.choice is None):
                raise CampaignError(f"{src} [vary] {name}: give exactly one of choice or grid")
            values = c.grid or c.choice or ()
            bad = [m for m in values if m not in plant_model.SUPPORTED_MODELS]
            if not values or bad:
                raise CampaignError(f"{src} [vary] {name}: {bad or 'nothing'} given; list models among "
                                    f"{', '.join(plant_model.SUPPORTED_MODELS)}")
            variations[name] = Variation(grid=c.grid, choice=c.choice)  # type: ignore[arg-type]
            continue
        v = parse(Variation, spec, f"{src} [vary] {name}")
        if v.choice is not None:
            raise CampaignError(f"{src} [vary] {name}: choice is for {', '.join(CATEGORICAL)}; use uniform or grid")
        if (v.uniform is None) == (v.grid is None):
            raise CampaignError(f"{src} [vary] {name}: give exactly one of uniform or grid")
        if name in FULL_STACK_ONLY and min(v.uniform or v.grid or (0.0,)) < 0.0:
            raise CampaignError(f"{src} [vary] {name}: must not be negative")
        if v.uniform is not None and not v.uniform[0] <= v.uniform[1]:
            raise CampaignError(f"{src} [vary] {name} uniform: lo must not exceed hi")
        if v.grid is not None and not v.grid:
            raise CampaignError(f"{src} [vary] {name} grid: list at least one value")
        half_period_s = 0.5 / base.control_rate_hz
        if name == "tick_jitter_s" and not max(v.uniform or v.grid or (0.0,)) < half_period_s:
            raise CampaignError(f"{src} [vary] tick_jitter_s: the mean lateness must stay below half a control "
                                f"period ({half_period_s:g} s: each draw is at most one period)")
        variations[name] = v
    kinds = {v.grid is not None for v in variations.values()}
    if kinds == {True, False}:
        raise CampaignError(f"{src} [vary]: use either uniform or choice (Monte Carlo) or grid for every variable, "
                            f"not both")
    if kinds == {True}:
        names = list(variations)
        samples = tuple(dict(zip(names, values))
                        for values in itertools.product(*(variations[n].grid for n in names)))
        mode = "grid"
    else:
        rng = np.random.default_rng(top.seed)
        def draw(v: Variation) -> float | str:
            if v.choice is not None:
                return v.choice[int(rng.integers(len(v.choice)))]
            return float(rng.uniform(*v.uniform))   # type: ignore[misc]
        samples = tuple({n: draw(v) for n, v in variations.items()} for _ in range(top.runs))
        mode = "monte_carlo"
    camp = Campaign(top.name, base, tuple(top.controllers), top.seed, mode, samples, success, src, top.commission)
    for _, _, ctrl, sample in camp.jobs()[:len(camp.controllers)]:
        build_scenario(camp, ctrl, sample, 0)             # refuse a bad combination before running
    return camp


def build_scenario(camp: Campaign, controller: str, sample: dict[str, Any], index: int) -> scenario_mod.Scenario:
    """The base scenario with this sample applied to the simulated world and ``controller`` on
    every follower; the robots keep their configuration."""
    base = camp.base
    sc = base if all(f.controller == controller for f in base.followers) else base.with_controller(controller)
    p = sc.plant
    fs = sample.get("friction_scale", 1.0)
    plant = dataclasses.replace(p, model=sample.get("plant_model", p.model), friction_rear_n=p.friction_rear_n * fs, friction_front_n=p.friction_front_n * fs,
                                friction_lateral_n=p.friction_lateral_n * fs,
                                mass_kg=p.mass_kg * sample.get("mass_scale", 1.0),
                                steer_tau_s=sample.get("steer_tau_s", p.steer_tau_s))
    radio = sc.radio
    if "radio_latency_s" in sample or "radio_loss_fraction" in sample:
        radio = dataclasses.replace(radio or RadioSpec(), latency_s=sample.get("radio_latency_s", 0.0),
                                    loss_fraction=sample.get("radio_loss_fraction", 0.0))
    followers = []
    for f in sc.followers:
        e = f.initial_error
        e = dataclasses.replace(e, along_m=sample.get("initial_along_m", e.along_m),
                                across_m=sample.get("initial_across_m", e.across_m),
                                heading_rad=sample.get("initial_heading_rad", e.heading_rad))
        followers.append(dataclasses.replace(f, initial_error=e))
    sensors = dataclasses.replace(sc.sensors, noise_fraction=sample.get("noise_fraction", sc.sensors.noise_fraction))
    faults = list(sc.faults)
    if sample.get("tick_jitter_s", 0.0) > 0.0:
        faults.append(scenario_mod.FaultSpec("tick_jitter", 0.0, duration_s=sc.duration_s,
                                             jitter_s=sample["tick_jitter_s"]))
    return dataclasses.replace(sc, name=f"{camp.name}#{index}", plant=plant, radio=radio,
                               followers=tuple(followers), sensors=sensors, faults=tuple(faults),
                               seed=camp.seed * 100003 + index, commissioning=None)


def commission_sample(camp: Campaign, sample_index: int) -> dict[str, Any]:
    """Sample ``sample_index``'s robots commissioned in their world (``firmware_py.hil.run.
    commission``): each robot's fragment as text (None where nothing was written) and how its
    drive ended. The robots' world does not depend on the controller: one per sample."""
    import tempfile
    from firmware_py.hil.run import commission
    sample = camp.samples[sample_index]
    sc = build_scenario(camp, camp.controllers[0], sample, sample_index)
    with tempfile.TemporaryDirectory(prefix=f"{camp.name}-{sample_index}-") as run_dir:
        reports = commission.commission(dataclasses.replace(sc, commissioning=camp.base.commissioning), run_dir)
        fragments = {}
        for name in sc.robot_names():
            path = commission.fragment_path(Path(run_dir), name)
            fragments[name] = path.read_text() if path.is_file() else None
    return {"sample": sample_index, "fragments": fragments,
            "outcomes": {n: {"outcome": r.get("outcome"), "reason": r.get("reason") or None}
                         for n, r in reports.items()}}


def run_job(camp: Campaign, job: tuple[int, int, str, dict[str, Any]],
            fragments: dict[str, str | None] | None = None) -> dict[str, Any]:
    """One row of the campaign (also what a Dask worker runs); ``fragments``: the sample's
    robots' commissioning fragments (their text), loaded as each robot loads its own."""
    import tempfile
    index, sample_index, controller, sample = job
    sc = build_scenario(camp, controller, sample, sample_index)
    with tempfile.TemporaryDirectory(prefix=f"{camp.name}-{index}-") as run_dir:
        if fragments is not None:
            from firmware_py.hil.run import commission
            for name, text in fragments.items():
                if text is not None:
                    commission.fragment_path(Path(run_dir), name).write_text(text)
            sc = commission.commissioned(sc, run_dir)
        out = sim.run(sc)
    followers = out.result["followers"]
    worst = max(followers, key=results.worst_rms)
    sep, brg = results.formation_rms(worst)
    nonfinite = sum(f["nonfinite_commands"] for f in followers)
    success = (out.aborted is None and nonfinite == 0 and sep is not None and sep <= camp.success.separation_rms_m
               and max(f["bearing_error_rms_settled_deg"] for f in followers) <= camp.success.bearing_rms_deg)
    last = max(f["separation_error_rms_last_quarter_m"] or math.inf for f in followers)
    return {"job": index, "sample": sample_index, "controller": controller, **sample,
            "commissioned": fragments is not None,
            "separation_rms_m": sep, "bearing_rms_deg": brg,
            "separation_rms_last_quarter_m": last if math.isfinite(last) else None,
            "settling_time_s": worst["settling_time_s"], "success": bool(success), "aborted": out.aborted is not None,
            "nonfinite_commands": nonfinite, "min_separation_m": out.result["min_separation_between_robots_m"]}


class _Job:
    def __init__(self, camp: Campaign, fragments: dict[int, dict[str, str | None]] | None = None) -> None:
        self.camp = camp
        self.fragments = fragments

    def __call__(self, job):
        return run_job(self.camp, job, None if self.fragments is None else self.fragments[job[1]])


class _Commission:
    def __init__(self, camp: Campaign) -> None:
        self.camp = camp

    def __call__(self, sample_index: int):
        return commission_sample(self.camp, sample_index)


def _map(fn, items: list, workers: int | None, scheduler: str | None, bar) -> list:
    """``fn`` over ``items`` in a local process pool or on a Dask scheduler, in order."""
    out: list = [None] * len(items)
    if scheduler:
        from distributed import Client, as_completed
        with Client(scheduler, timeout=30) as client:
            futures = {client.submit(fn, item, pure=False): i for i, item in enumerate(items)}
            for future in as_completed(futures):
                out[futures[future]] = future.result()
                if bar is not None:
                    bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for i, row in enumerate(pool.map(fn, items, chunksize=1)):
                out[i] = row
                if bar is not None:
                    bar.update(1)
    return out


def run(camp: Campaign, workers: int | None = None, scheduler: str | None = None,
        progress: bool = False) -> tuple[list[dict[str, Any]], list[dict[str, Any]] | None]:
    """Every row, in job order, from a local process pool or a Dask scheduler; and with
    ``commission``, each sample's commissioning (its robots' outcomes) first."""
    jobs = camp.jobs()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs) + (len(camp.samples) if camp.commission else 0), unit="run", desc=camp.name)
    commissioned = None
    fragments = None
    if camp.commission:
        commissioned = _map(_Commission(camp), list(range(len(camp.samples))), workers, scheduler, bar)
        fragments = {c["sample"]: c["fragments"] for c in commissioned}
        for c in commissioned:
            del c["fragments"]
    rows = _map(_Job(camp, fragments), jobs, workers, scheduler, bar)
    if bar is not None:
        bar.close()
    return rows, commissioned


def summarise(camp: Campaign, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per controller: success rate, percentiles of the worst follower's settled-window
    separation RMS (infinite for a run that did not settle), worst case; ranked."""
    table = []
    for ctrl in camp.controllers:
        mine = [r for r in rows if r["controller"] == ctrl]
        seps = np.array([r["separation_rms_m"] if r["separation_rms_m"] is not None else math.inf for r in mine])
        worst = mine[int(np.argmax(seps))]
        plants = sorted({r["plant_model"] for r in mine if "plant_model" in r})
        table.append({
            "controller": ctrl, "runs": len(mine),
            "success_rate": sum(r["success"] for r in mine) / len(mine),
            "success_by_plant": {m: sum(r["success"] for r in mine if r["plant_model"] == m)
                                 / sum(1 for r in mine if r["plant_model"] == m) for m in plants},
            # None: the percentile falls among the runs that did not settle
            "separation_rms_m_p50": _percentile(seps, 50),
            "separation_rms_m_p90": _percentile(seps, 90),
            "separation_rms_m_max": _percentile(seps, 100),
            "aborted": sum(r["aborted"] for r in mine),
            "worst": {k: worst[k] for k in VARIABLES if k in worst},
        })
    table.sort(key=lambda t: (-t["success_rate"], math.inf if t["separation_rms_m_p50"] is None
                              else t["separation_rms_m_p50"]))
    for rank, t in enumerate(table, 1):
        t["rank"] = rank
    return table


def _percentile(values: np.ndarray, q: float) -> float | None:
    """The ``q``-th percentile as one of the values (the nearest rank), None where it is a run
    that did not settle (infinite)."""
    ranked = np.sort(values)
    x = float(ranked[max(int(math.ceil(q / 100.0 * ranked.size)) - 1, 0)])
    return x if math.isfinite(x) else None


def markdown(camp: Campaign, summary: list[dict[str, Any]], wall_s: float, n_rows: int) -> str:
    def mm(x: float | None) -> str:
        return "not settled" if x is None else f"{1000 * x:.2f}"
    lines = [f"campaign {camp.name}: {n_rows} runs ({len(camp.samples)} {camp.mode.replace('_', ' ')} samples x "
             f"{len(camp.controllers)} controllers), seed {camp.seed}, {wall_s:.0f} s; success = every follower settled "
             f"(within 5 cm / 1 deg at least 10 s before the end) with a settled-window separation RMS <= "
             f"{1000 * camp.success.separation_rms_m:.0f} mm and bearing RMS <= {camp.success.bearing_rms_deg} deg",
             "", "| rank | controller | success | separation RMS p50 (mm) | p90 (mm) | worst (mm) | runaways | worst case |",
             "|---:|---|---:|---:|---:|---:|---:|---|"]
    for t in summary:
        worst = ", ".join(f"{k} {v}" if isinstance(v, str) else f"{k} {v:.3g}" for k, v in t["worst"].items())
        by_plant = ", ".join(f"{m} {100 * r:.0f} %" for m, r in t["success_by_plant"].items())
        lines.append(f"| {t['rank']} | {t['controller']} | {100 * t['success_rate']:.0f} %"
                     f"{f' ({by_plant})' if by_plant else ''} | "
                     f"{mm(t['separation_rms_m_p50'])} | {mm(t['separation_rms_m_p90'])} | "
                     f"{mm(t['separation_rms_m_max'])} | {t['aborted']} | {worst} |")
    return "\n".join(lines)


def plots(camp: Campaign, rows: list[dict[str, Any]], out_dir: str | Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(8, 4.5))
    data = [[max(r["separation_rms_last_quarter_m"] or 1e3, 1e-7) for r in rows if r["controller"] == c]
            for c in camp.controllers]
    ax.boxplot(data, tick_labels=camp.controllers, whis=(0, 100))
    ax.set_yscale("log")
    ax.axhline(camp.success.separation_rms_m, ls="--", c="k", lw=0.8)
    ax.set_ylabel("separation RMS, last 25 % (m)")
    ax.set_title(f"{camp.name}: separation RMS per controller (min-max whiskers)")
    fig.tight_layout()
    written.append(out / "separation_rms.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)
    varied = [k for k in VARIABLES if k in rows[0]]
    if varied:
        fig, axes = plt.subplots(len(varied), 1, figsize=(8, 2.2 * len(varied)), squeeze=False)
        for ax, var in zip(axes[:, 0], varied):
            for c in camp.controllers:
                mine = [r for r in rows if r["controller"] == c]
                ax.scatter([r[var] for r in mine], [max(r["separation_rms_last_quarter_m"] or 1e3, 1e-7) for r in mine],
                           s=8, label=c)
            ax.set_yscale("log")
            ax.set_xlabel(var)
            ax.set_ylabel("sep RMS, last 25 % (m)")
        axes[0, 0].legend(fontsize=7, ncol=3)
        fig.tight_layout()
        written.append(out / "separation_vs_parameters.png")
        fig.savefig(written[-1], dpi=90)
        plt.close(fig)
    return written


def execute(path: str | Path, workers: int | None = None, scheduler: str | None = None,
            progress: bool = False, max_samples: int | None = None, robot: Sequence[str] = (), untold: bool = False,
            ) -> tuple[Campaign, list[dict[str, Any]], list[dict[str, Any]], float, list[dict[str, Any]] | None]:
    """Load, run and summarise a campaign (``untold``: its robots not commissioned, whatever
    the file says); the last value: each sample's commissioning, None without."""
    camp = load(path, max_samples, robot)
    if untold:
        camp = dataclasses.replace(camp, commission=False)
    t0 = time.perf_counter()
    rows, commissioned = run(camp, workers, scheduler, progress)
    return camp, rows, summarise(camp, rows), time.perf_counter() - t0, commissioned
