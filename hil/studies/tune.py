"""Gain tuner: ``python -m firmware_py tune SCENARIO... --controller NAME``.

Search: CMA-ES (``cma``, N. Hansen's pycma) over the chosen gains, each mapped to [0, 10] on
a log scale between its bounds (so a gain of 0.1 and one of 100 move alike), with box
bounds, a seed, and the optimiser's whole state (RNG included) pickled after every
generation: a run stopped and resumed with the same ``--state`` gives the same result as
one run straight through. Evaluations of a generation run in a process pool.

Cost of a gain set (lower is better), averaged over every follower of every scenario:

    J = log(1 + sep_rms / 1 cm + bearing_rms / 0.1 deg)        errors, last 25 %
      + settle / duration                                    (duration when never settled)
      + 0.1 (rms tau / 10 N m + rms u / 0.6 rad)             effort
      + 2 (fraction of ticks at the torque or steering limit) limit hitting

and J = 10 for a run with a non-finite command or a runaway plant. The output is a TOML
of the tuned gains that a scenario includes with ``gains_file`` (a robot config will too).
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from firmware_py.controllers import FORMATION_CONTROLLERS
from firmware_py.hil import scenario as scenario_mod
from firmware_py.hil.run import results, sim

FAIL_COST = 10.0
SCALE = 10.0


@dataclass(frozen=True)
class Param:
    name: str
    lo: float
    hi: float

    def to_unit(self, value: float) -> float:
        value = min(max(value, self.lo), self.hi)
        return SCALE * math.log(value / self.lo) / math.log(self.hi / self.lo)

    def from_unit(self, z: float) -> float:
        z = min(max(z, 0.0), SCALE)
        value = self.lo * math.exp(z / SCALE * math.log(self.hi / self.lo))
        return min(max(value, self.lo), self.hi)      # never outside by a rounding


# default search spaces (scalar gains; bounds span what makes physical sense for the robot)
SPACES: dict[str, tuple[Param, ...]] = {
    "lyapunov_nn": (Param("k", 0.1, 100.0), Param("k3", 0.1, 100.0), Param("k4", 1.0, 300.0),
                    Param("k5", 1.0, 300.0), Param("k1", 1.0, 50.0), Param("k5_small", 0.5, 50.0),
                    Param("composite", 0.1, 10.0), Param("nn_gain1", 0.05, 5.0), Param("nn_k_new1", 0.005, 1.0)),
    "backstepping_nn": (Param("k_vf", 0.02, 2.0), Param("k_wf", 0.1, 10.0), Param("k1", 1.0, 50.0),
                        Param("k4", 5.0, 50.0), Param("nn_gain", 1.0, 100.0), Param("nn_k", 0.05, 10.0),
                        Param("ki_v_per_s", 0.05, 5.0)),
    "sdre_nn": (Param("riccati_gain1", 0.01, 10.0), Param("riccati_gain2", 1e-5, 0.1),
                Param("riccati_k_new1", 0.001, 1.0)),
    "offset_p": (Param("pos_p_per_s", 0.05, 5.0), Param("heading_p_per_s", 0.2, 10.0)),
}


def run_cost(run: results.SimRun) -> float:
    """J of one simulated run (see the module docstring)."""
    if run.aborted:
        return FAIL_COST
    res = run.result
    p = run.scenario.plant
    n = run.t_s.size
    tail = slice(int(0.75 * n), n)
    costs = []
    for f, tr in zip(res["followers"], run.followers):
        if f["nonfinite_commands"]:
            return FAIL_COST
        tau, u = tr.array("tau_n_m"), tr.array("steer_cmd_rad")
        at_limit = (np.abs(tau) >= 0.999 * p.drive_torque_limit_n_m) | (np.abs(u) >= 0.999 * p.steer_limit_rad)
        settle = f["settling_time_s"] if f["settling_time_s"] is not None else run.scenario.duration_s
        # the last quarter's RMS: defined for every run, so that the search sees a slope
        costs.append(math.log1p(f["separation_error_rms_last_quarter_m"] / 0.01 + f["bearing_error_rms_last_quarter_deg"] / 0.1)
                     + settle / run.scenario.duration_s
                     + 0.1 * (float(np.sqrt(np.mean(tau[tail] ** 2))) / 10.0 + float(np.sqrt(np.mean(u[tail] ** 2))) / 0.6)
                     + 2.0 * float(np.mean(at_limit)))
    return float(np.mean(costs))


@dataclass(frozen=True)
class FormationCost:
    """The tuner's objective: a gain set -> J over the scenarios (picklable for the pool)."""

    scenarios: tuple[scenario_mod.Scenario, ...]
    controller: str

    def with_gains(self, sc: scenario_mod.Scenario, gains: dict[str, float]) -> scenario_mod.Scenario:
        followers = []
        for f in sc.followers:
            if f.controller == self.controller:
                f = dataclasses.replace(f, gains=dataclasses.replace(f.gains, **gains))
            followers.append(f)
        return dataclasses.replace(sc, followers=tuple(followers))

    def __call__(self, gains: dict[str, float]) -> float:
        total = 0.0
        for sc in self.scenarios:
            candidate = self.with_gains(sc, gains)
            try:
                FORMATION_CONTROLLERS[self.controller].check(
                    sim.follower_params(candidate, candidate.followers[0]))
            except ValueError:
                return FAIL_COST
            total += run_cost(sim.run(candidate))
        return total / len(self.scenarios)


class _Evaluate:
    """Unit vector -> cost, for a process pool."""

    def __init__(self, objective: Callable[[dict[str, float]], float], space: Sequence[Param]) -> None:
        self.objective, self.space = objective, tuple(space)

    def __call__(self, z: Sequence[float]) -> float:
        return float(self.objective({p.name: p.from_unit(v) for p, v in zip(self.space, z)}))


@dataclass
class TuneResult:
    best: dict[str, float]
    best_cost: float
    generations: int
    evaluations: int
    history: list[float]           # best cost after each generation
    wall_s: float


def optimize(objective: Callable[[dict[str, float]], float], space: Sequence[Param], x0: dict[str, float],
             seed: int, generations: int, popsize: int | None = None, state_path: str | Path | None = None,
             workers: int = 1, progress: bool = False, sigma0: float = 2.0) -> TuneResult:
    """Minimise ``objective`` over ``space`` with CMA-ES; resumable through ``state_path``."""
    import cma
    space = tuple(space)
    spec = {"space": [dataclasses.astuple(p) for p in space], "x0": dict(x0), "seed": seed, "popsize": popsize,
            "sigma0": sigma0}
    state_file = Path(state_path) if state_path else None
    wall0 = time.perf_counter()
    if state_file is not None and state_file.exists():
        saved = pickle.loads(state_file.read_bytes())
        if saved["spec"] != spec:
            raise ValueError(f"{state_file}: this state belongs to another search (space, start, seed or "
                             f"population differ); remove it or use another --state")
        es, history, evaluations = saved["es"], saved["history"], saved["evaluations"]
    else:
        opts = {"bounds": [0.0, SCALE], "seed": seed, "verbose": -9}
        if popsize:
            opts["popsize"] = popsize
        es = cma.CMAEvolutionStrategy([p.to_unit(x0[p.name]) for p in space], sigma0, opts)
        history, evaluations = [], 0
    evaluate = _Evaluate(objective, space)
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=generations, initial=len(history), unit="gen", desc="tune")
    try:
        while len(history) < generations:
            xs = es.ask()
            costs = list(pool.map(evaluate, xs)) if pool else [evaluate(x) for x in xs]
            es.tell(xs, costs)
            evaluations += len(xs)
            history.append(float(es.result.fbest))
            if state_file is not None:
                state_file.parent.mkdir(parents=True, exist_ok=True)
                tmp = state_file.with_suffix(state_file.suffix + ".tmp")
                tmp.write_bytes(pickle.dumps({"spec": spec, "es": es, "history": history, "evaluations": evaluations}))
                tmp.replace(state_file)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=f"{history[-1]:.4f}")
    finally:
        if pool:
            pool.shutdown()
        if bar is not None:
            bar.close()
    best = {p.name: p.from_unit(v) for p, v in zip(space, es.result.xbest)}
    return TuneResult(best, float(es.result.fbest), len(history), evaluations, history,
                      time.perf_counter() - wall0)


def gains_toml(controller: str, gains: dict[str, float], comment: Iterable[str]) -> str:
    lines = [f"# {line}" for line in comment]
    lines.append(f"# include from a scenario: gains_file = \"<this file>\" in the follower's table ({controller})")
    for name, value in gains.items():
        lines.append(f"{name} = {value:.6g}")
    return "\n".join(lines) + "\n"


def tune(scenario_paths: Sequence[str | Path], controller: str, out: str | Path, seed: int = 1,
         generations: int = 10, popsize: int | None = None, params: Sequence[str] | None = None,
         state_path: str | Path | None = None, workers: int = 1, progress: bool = False) -> TuneResult:
    if controller not in SPACES:
        raise ValueError(f"no search space for {controller!r}; tunable: {', '.join(sorted(SPACES))}")
    space = SPACES[controller]
    if params:
        unknown = set(params) - {p.name for p in space}
        if unknown:
            raise ValueError(f"not tunable for {controller}: {', '.join(sorted(unknown))}")
        space = tuple(p for p in space if p.name in params)
    scenarios = tuple(scenario_mod.load(p) for p in scenario_paths)
    scenarios = tuple(sc if any(f.controller == controller for f in sc.followers) else sc.with_controller(controller)
                      for sc in scenarios)
    start = next(f.gains for sc in scenarios for f in sc.followers if f.controller == controller)
    x0 = {p.name: getattr(start, p.name) for p in space}
    result = optimize(FormationCost(scenarios, controller), space, x0, seed, generations, popsize, state_path,
                      workers, progress)
    comment = [f"gains for {controller}, found by `python -m firmware_py tune` (CMA-ES, seed {seed}, "
               f"{result.generations} generations, {result.evaluations} evaluations, {result.wall_s:.0f} s)",
               f"cost J = {result.best_cost:.4f} (start {FormationCost(scenarios, controller)(x0):.4f}) over: "
               + ", ".join(sc.name for sc in scenarios)]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(gains_toml(controller, result.best, comment))
    return result
