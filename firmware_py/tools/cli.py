"""Command line: python -m firmware_py COMMAND ... (each command: python -m firmware_py COMMAND -h).

  sim SCENARIO [--result R.json] [--plots DIR] [--realtime] [--tlogs DIR] [--record DIR]   run a scenario (HIL), print its summary
  sim SCENARIO --report DIR                           the same, everything into one report folder
                                                      (SCENARIO: a file, or a shipped one's name: sim thesis-sec5)
  run --config robot.toml [--duration S] [--summary J]   the robot's runtime (what systemd starts)
  replay LOG --result R.json [--robot NAME] [--run N] [--param NAME=V]...   a recorded log through the runtime
  replay LOG --through-plant [--controller C] --result R.json      ... closed loop through a simulated plant
                                                      (exit 3: the plant ran away; 4: the log is damaged)
  replay LOG --lead [--controller C,C] --result R.json             ... a recorded vehicle leads two followers
  log info|export|plot LOG [--robot NAME] [--to csv|tlog] [--out P]  inspect, export, plot a log
  log recover LOG --out DIR                          torn or damaged segments rebuilt whole and indexed
  log convert OLD_LOG --out DIR                      a version-1 (.fwrec) log as MCAP
  import comma2k19|f1tenth OUT_DIR [--dataset DS1]   a real recording as a log (MNAV, encoder bytes)
  faults [--controller C]... [--quick] [--json F]    the fault matrix (exit 1 on any failed case)
  gcs --url udpin:0.0.0.0:14550 [...]                 the base-station tool (python -m firmware_py gcs -h)
  compare SCENARIO.toml... [--controller NAME]... [--plant MODEL]...   a markdown table of controllers per scenario
  results [NAME...] [--quick] [--render-only]        run the studies behind the docs' tables, render the tables
  tune SCENARIO.toml... --controller NAME            search gains (CMA-ES), write a gains TOML
  campaign CAMPAIGN.toml [--scheduler ADDR] [--robot T.K=V]   robustness campaign, locally or on Dask
  estimate DATASET --format comma2k19|f1tenth --result R.json   the filter on a real recording
  dump FILE --device mnav|maestro|encoder            decode a raw byte capture, one JSON per frame
  params [--config robot.toml] [--markdown OUT] [--parm OUT]   the parameter reference and a defaults .parm
  reference [--out docs]                             the robot config and scenario format references
  bench sim [--scenario S] [--json OUT]              speed of the runner against the plant alone
  bench riccati [--scenario S] [--json OUT]          our CARE solver against scipy's, tick by tick
  bench codecs [--json OUT]                          decode throughput of every device codec
  bench nav [--json OUT]                             navigation filter cost per IMU sample (EKF vs UKF)
  bench link [--json OUT]                            MAVLink link cost per tick and decode speed vs pymavlink
  bench runtime [--json OUT]                         on-board cost per tick by phase and controller, start-up, memory
  bench replay [--json OUT]                          open-loop replay speed per robot against reading the log
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Sequence

from firmware_py import ERROR_PREFIX, __version__


def _write_json(path: str | Path, data: Any) -> None:
    from firmware_py.kernel.files import write_atomic
    write_atomic(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def _cmd_gcs(args: list[str]) -> int:
    from firmware_py.tools import basestation
    return basestation.main(args)


def _cmd_sim(args: argparse.Namespace) -> int:
    from firmware_py.hil import scenario
    from firmware_py.hil.run import results, sim
    sc = scenario.load(args.scenario)
    if args.controller:
        try:
            sc = sc.with_controller(args.controller)
        except scenario.ScenarioError as exc:
            raise scenario.ScenarioError(f"--controller: {exc}") from None
    result, plots, tlogs, record = args.result, args.plots, args.tlogs, args.record
    if args.report:                     # the whole report folder
        report = Path(args.report)
        result, plots, tlogs = result or report / "result.json", plots or report / "plots", tlogs or report / "tlogs"
        record = record or (report / "log" if sc.sensors.mode == "emulated" else None)
    if record and sc.sensors.mode != "emulated":
        raise scenario.ScenarioError(f"{args.scenario}: --record needs [sensors] mode = \"emulated\" (the recorder "
                                     f"is the runtime's, which only full-stack HIL runs)")
    from firmware_py.hil.run import commission
    where = (Path(args.report) / "commissioning") if args.report else None
    sc, commissioned = commission.prepare(sc, where, progress=not args.no_progress and sys.stderr.isatty(),
                                          force=args.commission)
    if commissioned is not None:
        for name, r in commission.summary(commissioned).items():
            print(f"commissioning {name}: {r['outcome']}{' (' + r['reason'] + ')' if r['reason'] else ''}, "
                  f"{r['values_written']} values written, {len(r['not_written'])} not"
                  f"{' (' + r['files']['report'] + ')' if r['files'].get('report') else ''}", file=sys.stderr)
    live = None
    if args.live:
        from firmware_py.hil.run.live import LiveView
        live = LiveView(["leader", *(f.name for f in sc.followers)],
                        [f.name for f in sc.followers], host=args.live_host, port=args.live_port,
                        speed=0.0 if args.realtime else args.live_speed)
        print(f"live: ws://{args.live_host}:{live.port} (Foxglove: open a connection, "
              f"layout docs/foxglove/firmware_py.json)", file=sys.stderr)
    try:
        out = sim.run(sc, progress=not args.no_progress and sys.stderr.isatty() and live is None,
                      realtime=args.realtime, tlog_dir=tlogs, record_dir=record, run_dir=args.run_dir, live=live)
    finally:
        if live is not None:
            live.close()
    if commissioned is not None:
        out.result["commissioning"] = commission.summary(commissioned)
    if result:                          # else the summary alone
        _write_json(result, out.result)
    if plots:
        from firmware_py.hil.run.plots import write_plots
        write_plots(out, plots)
    table = results.summary_table(out.result)
    print(table)
    if args.report:
        from firmware_py.kernel.files import write_atomic
        write_atomic(Path(args.report) / "summary.md", table + "\n")
        print(f"report: {args.report}/ (result.json, summary.md, plots/, tlogs/{', log/' if record else ''})")
    if out.aborted:
        print(f"run stopped at {out.aborted['t_s']:.2f} s: {out.aborted['reason']}", file=sys.stderr)
        return 3
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from firmware_py.hil.replay import open_loop as replay
    from firmware_py.hil.run.results import formation_cell
    log = replay.load(args.log, args.robot, args.run)
    bar = None
    if not args.no_progress and sys.stderr.isatty():
        from tqdm import tqdm
        bar = tqdm(total=len(log.times), unit="rec", desc=f"replay {log.robot}", mininterval=0.5, leave=False)

    def progress(i: int, n: int) -> None:
        bar.total = n
        bar.n = i
        bar.refresh()
    overrides = replay.parse_overrides(args.param or [])
    if args.lead:
        from firmware_py.hil.replay import lead as replay_formation
        rows = []
        for controller in args.controller.split(",") if args.controller else ["sdre"]:
            result = replay_formation.run(log, controller.strip())
            rows.append(result)
            for f in result["followers"]:
                est = f["separation_error_vs_leader_estimate_rms_last_quarter_m"]
                print(f"{log.robot} leads {f['name']} ({f['controller']}, {f['bearing_deg']:+.1f} deg): separation / "
                      f"bearing RMS {formation_cell(f)} over the settled window against the recording's reference "
                      f"(last quarter {1000 * f['separation_error_rms_last_quarter_m']:.1f} mm; against the leader's "
                      f"broadcast estimate {'-' if est is None else f'{1000 * est:.1f} mm'}), "
                      f"non-finite {f['nonfinite_commands']}")
        _write_json(args.result, rows if len(rows) > 1 else rows[0])
        return 0
    if args.through_plant:
        from firmware_py.hil.replay import through_plant as replay_plant
        result = replay_plant.run(log, args.controller, overrides, args.key_file, args.accept_damage)
        trace = result.pop("trace")
        _write_json(args.result, result)
        if args.plots:
            replay_plant.plot(trace, result, args.plots)
        settle = result["settling_time_s"]
        settle_text = "never" if settle is None else f"at {settle:.1f} s"
        for what, d in result["log_damage"].items():
            if d["damage"]:
                print(f"{log.robot}: its {'truth ' if what == 'truth' else ''}log is damaged: {d['damage']}"
                      + (" (the replay ends where it does)" if not d["corrupt_records"] else " (replayed anyway)"),
                      file=sys.stderr)
        print(f"{log.robot} through a simulated plant with {result['controller']}: separation / bearing RMS "
              f"{formation_cell(result, 2)} over the settled window against {result['formation_scored_against']}, "
              f"settled {settle_text}, non-finite {result['nonfinite_commands']}; "
              f"{result['realtime_factor'] or 0:.0f}x real time")
        if result["pose_error_vs_truth_rms_m"] is not None:
            print(f"  the replayed plant against the recorded truth: position RMS "
                  f"{1000 * result['pose_error_vs_truth_rms_m']:.1f} mm, heading RMS "
                  f"{result['heading_error_vs_truth_rms_deg']:.3f} deg")
        if result["aborted"]:
            print(f"stopped at {result['aborted']['t_s']:.2f} s: {result['aborted']['reason']}", file=sys.stderr)
            return 3
        return 0
    if args.controller:
        raise replay.ReplayError("--controller needs --through-plant (open loop replays the recorded controller)")
    out = replay.run(log, overrides, args.key_file, progress if bar else None)
    if bar is not None:
        bar.close()
    result = replay.report(out)
    _write_json(args.result, result)
    _say_damage(log.robot, log.stats)
    first = result.get("first_divergence")
    where = "none" if first is None else f"at {first['t_s']:.3f} s (tick {first['tick']})"
    speed = f"{log.duration_s:.1f} s replayed in {out.wall_s:.2f} s ({result['realtime_factor'] or 0:.0f}x real time)"
    if result["commands_total"]:
        print(f"{log.robot}: {result['commands_identical']} of {result['commands_total']} commands bit-identical; "
              f"first divergence {where}; {speed}")
    else:                               # an imported recording: nobody drove it with our runtime
        print(f"{log.robot}: the log records no drive commands to compare (an imported recording); "
              f"the runtime ran on its device bytes: {speed}")
    if "estimation" in result and result["estimation"]:
        e = result["estimation"]
        print(f"estimate against the recording's truth: position RMS {e['position_error_rms_m']:.3f} m, "
              f"heading RMS {e['heading_error_rms_deg']:.2f} deg")
    return 0


def _cmd_log(args: argparse.Namespace) -> int:
    """One robot's log, or each robot's of a fleet's folder (``--out`` then a folder for all)."""
    from firmware_py.onboard.recorder.reader import ReadStats
    from firmware_py.tools import logtool
    if args.action == "recover":
        if not args.out:
            raise logtool.LogToolError("log recover LOG --out DIR: say where the rebuilt segments go")
        rows = logtool.recover(args.log, args.out)
        for r in rows:
            state = ("whole" if r["was_whole"] else "rebuilt") if r["written"] else "nothing to rebuild (not MCAP)"
            damage = [f"{r['corrupt_records']} damaged record(s) left out"] if r["corrupt_records"] else []
            if r["torn_tail"]:
                damage.append("a torn tail")
            print(f"{r['segment']}: {state}, {r['messages']} messages"
                  + (f"; {', '.join(damage)} ({r['skipped_bytes']} bytes)" if damage else "") + f" -> {args.out}")
        if args.json:
            _write_json(args.json, rows)
        return 0
    if args.action == "convert":
        if not args.out:
            raise logtool.LogToolError("log convert OLD_LOG --out NEW_LOG: say where the MCAP log goes")
        for robot, c in logtool.convert(args.log, args.out).items():
            skipped = []
            if c["corrupt_records"]:
                skipped.append(f"{c['corrupt_records']} damaged record(s) skipped ({c['skipped_bytes']} bytes)")
            for kind, n in c["unknown_kinds"].items():
                skipped.append(f"{n} record(s) of unknown kind {kind} skipped")
            print(f"{robot}: {c['records']} records in {c['runs']} run(s) -> {args.out}"
                  + (f" ({'; '.join(skipped)})" if skipped else ""))
        return 0
    logs = logtool.robots(args.log, args.robot)
    fleet = len(logs) > 1
    if args.raw and args.action != "export":
        raise logtool.LogToolError("--raw PORT is an export: log export LOG --raw PORT")
    infos, plotted = {}, 0
    for directory, robot in logs:
        if fleet:
            print(f"== {robot} ==")
        stats = ReadStats()
        if args.action == "info":
            infos[robot] = logtool.info(directory, robot)
            print(logtool.format_info(infos[robot]))
            continue                            # info says the damage itself
        if args.action == "export" and args.raw:
            out = _fleet_out(args.out, fleet, f"{robot}-{args.raw}.bin")
            n = logtool.export_raw(directory, robot, args.raw, out, args.direction, stats)
            print(f"{out}: {n} bytes the {'device sent' if args.direction == 'in' else 'robot sent'} on {args.raw}")
        elif args.action == "export" and args.to == "tlog":
            out = _fleet_out(args.out, fleet, f"{robot}.tlog")
            counts = logtool.export_tlog(directory, robot, out, stats=stats)
            print(f"{out}: {counts['frames_in']} frames in, {counts['frames_out']} out, "
                  f"{counts['unframed_bytes']} bytes outside frames")
        elif args.action == "export":
            paths = logtool.export_csv(directory, robot, _fleet_out(args.out, fleet, f"{robot}-csv", robot), stats)
            print("\n".join(str(p) for p in paths))
        else:
            try:
                paths = logtool.plot(directory, robot, args.out or f"{robot}-plots", stats)
            except logtool.NothingToPlot as exc:
                if not fleet:
                    raise
                print(f"  nothing to plot: {exc}")
                continue
            plotted += len(paths)
            print("\n".join(str(p) for p in paths))
        _say_damage(robot, stats)
    if args.action == "plot" and fleet and not plotted:
        raise logtool.LogToolError(f"{args.log}: no robot's log in it has anything to plot")
    if args.json and args.action == "info":
        _write_json(args.json, infos if fleet else next(iter(infos.values())))
    return 0


def _say_damage(robot: str, stats: Any) -> None:
    """A reader path's word on what it left out of a damaged log (stderr), nothing when whole."""
    if stats.damaged:
        print(f"{robot}: the log is damaged: {stats.damage()}; the output holds what was readable "
              f"({stats.records} records)", file=sys.stderr)


def _fleet_out(out: str | None, fleet: bool, default: str, sub: str | None = None) -> Path:
    """Where one robot's export goes: ``out`` (a folder for a fleet: each robot's file in it,
    or ``sub`` under it), else ``default`` here."""
    if out is None:
        return Path(default)
    if not fleet:
        return Path(out)
    return Path(out) / (sub or default)


def _cmd_faults(args: argparse.Namespace) -> int:
    from firmware_py.hil.studies import fault_matrix
    controllers = tuple(args.controller) if args.controller else fault_matrix.CONTROLLERS
    rows = fault_matrix.run(controllers, quick=args.quick, workers=args.workers, progress=not args.no_progress)
    text = fault_matrix.table(rows)
    print(text)
    if args.json:
        _write_json(args.json, rows)
    failed = [r for r in rows if not r["passed"]]
    print(f"{len(rows) - len(failed)} of {len(rows)} cases pass")
    return 1 if failed else 0


def _cmd_import(args: argparse.Namespace) -> int:
    from firmware_py.hil.data import importers
    path = importers.import_dataset(args.kind, args.out, args.dataset, args.path, replace=args.replace)
    print(f"{path}: {path.stat().st_size} bytes")
    return 0


def _positive_seconds(text: str) -> float:
    """An option's duration: a finite number of seconds above 0 (argparse: exit 2 naming it)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds above 0, got {text!r}")
    return value


OUTPUT_FILES = ("summary", "result", "json")     # the options that name a file a command writes


def _writable(option: str, path: str | None) -> str | None:
    """Why an output named on the command line cannot be written (checked before a run, not after it)."""
    if path is None:
        return None
    parent = Path(path).resolve().parent
    if Path(path).is_dir():
        return f"{option} {path}: is a directory"
    if not parent.is_dir():
        return f"{option} {path}: no such directory {parent}"
    if not os.access(parent, os.W_OK):
        return f"{option} {path}: cannot write in {parent}"
    return None


def _cmd_run(args: argparse.Namespace) -> int:
    from firmware_py.onboard import service
    return service.run(args.config, args.duration, args.summary)


def _cmd_commission(args: argparse.Namespace) -> int:
    if args.plots:
        report = Path(args.plots)
        if not report.is_file():
            print(f"{ERROR_PREFIX} --plots {report}: no such report", file=sys.stderr)
            return 2
        from firmware_py.hil.run.commission_plots import write_plots
        try:
            for path in write_plots(report, args.out or report.parent):
                print(path)
        except (OSError, ValueError, KeyError) as exc:
            print(f"{ERROR_PREFIX} --plots {report}: {exc}", file=sys.stderr)
            return 2
        return 0
    missing = [o for o, v in (("--config", args.config), ("--radius", args.radius), ("--speed", args.speed)) if v is None]
    if missing:
        print(f"{ERROR_PREFIX} commission needs {', '.join(missing)} (or --plots REPORT)", file=sys.stderr)
        return 2
    from firmware_py.onboard import service
    for name, value in (("--radius", args.radius), ("--speed", args.speed)):
        if not (math.isfinite(value) and value > 0):
            print(f"{ERROR_PREFIX} {name}: must be a positive number, got {value}", file=sys.stderr)
            return 2
    return service.run(args.config, args.duration, args.summary, commission=(args.radius, args.speed))


def _refused_followers(sc) -> dict[str, str]:
    """The followers whose controller refuses their formation (name -> why), with every
    follower that follows one of them."""
    from firmware_py.controllers import FORMATION_CONTROLLERS
    from firmware_py.controllers.api import FollowerParams
    refused: dict[str, str] = {}
    for f in sc.followers:
        try:
            FORMATION_CONTROLLERS[f.controller].check(FollowerParams.configured(sc.controller_model(), f.gains,
                                                                                f.formation))
        except ValueError as exc:
            refused[f.name] = str(exc)
    grew = True
    while grew:
        grew = False
        for f in sc.followers:
            if f.name not in refused and f.follows in refused:
                refused[f.name], grew = f"it follows {f.follows}, which is n/a", True
    return refused


def _compare_run(sc: Any) -> dict[str, Any]:
    from firmware_py.hil.run import sim
    return sim.run(sc).result


def _cmd_results(args: argparse.Namespace) -> int:
    from firmware_py.hil.studies import results
    if args.list:
        print(results.listing())
        return 0
    return results.run(args.names, quick=args.quick, render_only=args.render_only)


def _cmd_compare(args: argparse.Namespace) -> int:
    from firmware_py.hil import scenario
    from firmware_py.hil.run import results
    import dataclasses

    from firmware_py.hil.world import plant as plant_model
    if args.own and args.controller:
        raise scenario.ScenarioError("compare: --own or --controller, not both")
    controllers: list[str | None] = [None] if args.own else args.controller or ["backstepping_nn", "offset_p"]
    for model in args.plant or []:
        if model not in plant_model.SUPPORTED_MODELS:
            raise scenario.ScenarioError(f"--plant {model!r}: one of {plant_model.SUPPORTED_MODELS}")
    loaded = [scenario.load(path) for path in args.scenarios]
    if args.plant:                               # each scenario on each plant, named by it
        loaded = [dataclasses.replace(sc, name=f"{sc.name} ({model})", plant=dataclasses.replace(sc.plant, model=model))
                  for sc in loaded for model in args.plant]
    records: list[dict[str, Any]] = []           # per (scenario, follower, column), in table order
    jobs = []
    for base in loaded:
        for ctrl in controllers:
            sc = base if ctrl is None or all(f.controller == ctrl for f in base.followers) else base.with_controller(ctrl)
            column = ctrl or "own"
            refused = _refused_followers(sc)      # a formation the controller has no law for
            for f in sc.followers:
                if f.name in refused:
                    print(f"{base.name}, {f.name}, {column}: n/a: {refused[f.name]}", file=sys.stderr)
                    records.append({"scenario": base.name, "column": column, "name": f.name, "formation": f.formation,
                                    "controller": ctrl, "refused": refused[f.name]})
            kept = tuple(f for f in sc.followers if f.name not in refused)
            if kept:
                jobs.append((base.name, column, dataclasses.replace(sc, followers=kept)))
    runs = [sc for _, _, sc in jobs]
    if args.workers > 1:                          # every run is deterministic: the same rows in any order
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            outcomes = list(pool.map(_compare_run, runs))
    else:
        outcomes = [_compare_run(sc) for sc in runs]
    for (name, column, _), res in zip(jobs, outcomes):
        records.extend({"scenario": name, "column": column, **f, "aborted": res.get("aborted")}
                       for f in res["followers"])
    columns = [c or "own" for c in controllers]
    place = {(sc.name, f.name): (i, j) for i, sc in enumerate(loaded) for j, f in enumerate(sc.followers)}
    records.sort(key=lambda r: (*place[(r["scenario"], r["name"])], columns.index(r["column"])))
    print(results.compare_table(results.compare_rows(records), columns))
    if args.json:
        _write_json(args.json, {"columns": columns, "records": records})
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from firmware_py.hil.studies import tune
    out = args.out or f"out/tuned-{args.controller}.toml"
    state = args.state or f"out/tune-{args.controller}.state"
    result = tune.tune(args.scenarios, args.controller, out, seed=args.seed, generations=args.generations,
                       popsize=args.popsize, params=args.params.split(",") if args.params else None,
                       state_path=state, workers=args.workers, progress=not args.no_progress and sys.stderr.isatty())
    print(f"best cost {result.best_cost:.4f} after {result.generations} generations "
          f"({result.evaluations} evaluations, {result.wall_s:.0f} s); gains written to {out}")
    for name, value in result.best.items():
        print(f"  {name} = {value:.6g}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from firmware_py.hil.studies import campaign
    camp, rows, summary, wall, commissioned = campaign.execute(
        args.campaign, workers=args.workers, scheduler=args.scheduler,
        progress=not args.no_progress and sys.stderr.isatty(), max_samples=args.max_samples, robot=args.robot or (),
        untold=args.untold)
    print(campaign.markdown(camp, summary, wall, len(rows)))
    if args.json:
        _write_json(args.json, {"campaign": camp.name, "seed": camp.seed, "mode": camp.mode, "wall_s": wall,
                                "duration_s": camp.base.duration_s, "commissioned": camp.commission,
                                "engine": args.scheduler or f"process pool ({args.workers or os.cpu_count()} workers)",
                                "summary": summary, "rows": rows, "commissioning": commissioned})
    if args.plots:
        campaign.plots(camp, rows, args.plots)
    return 0


def _cmd_estimate(args: argparse.Namespace) -> int:
    from firmware_py.hil.data import datasets, estimate
    path = Path(args.dataset)
    if not path.is_dir():
        raise ValueError(f"{path}: not a dataset directory")
    rec = datasets.load_comma2k19(path) if args.format == "comma2k19" else datasets.load_f1tenth(path.name, path)
    outage = None
    if args.gps_outage:
        try:
            start, duration = (float(x) for x in args.gps_outage.split(","))
        except ValueError:
            raise ValueError(f"--gps-outage {args.gps_outage!r}: expected START,DURATION in seconds") from None
        outage = (start, duration)
    track, nav = estimate.run(rec, outage=outage)
    result = estimate.score(rec, track, nav, outage)
    _write_json(args.result, result)
    if args.plots:
        estimate.plots(rec, track, args.plots)
    keys = ("position_error_rms_m", "position_error_max_m", "heading_error_rms_deg", "speed_error_rms_mps",
            "final_position_error_m", "outage_end_error_m", "odometry_error_rms_m")
    print(", ".join(f"{k} {result[k]:.3f}" for k in keys if k in result))
    return 0


def _cmd_dump(args: argparse.Namespace) -> int:
    """One JSON object per decoded frame, then one line of counters (like mavlogdump.py)."""
    import dataclasses
    from firmware_py.drivers.registry import decoder
    dec = decoder(args.device)
    path = Path(args.file)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror}") from None
    out = sys.stdout
    for start in range(0, max(len(data), 1), args.chunk):
        for msg in dec.feed(data[start:start + args.chunk], 0):
            record = {"type": type(msg).__name__, **dataclasses.asdict(msg)}
            out.write((json.dumps(record) if args.format == "jsonl" else repr(msg)) + "\n")
    counters = {"type": "counters", **dec.counters.as_dict()}
    out.write((json.dumps(counters) if args.format == "jsonl" else repr(counters)) + "\n")
    return 0


def _cmd_params(args: argparse.Namespace) -> int:
    from firmware_py.kernel.files import write_atomic
    from firmware_py.tools import paramdoc
    path = Path(args.config) if args.config else paramdoc.DEFAULT_CONFIG
    registry = paramdoc.registry_of(path)
    source = f"deploy/{path.name}" if path.resolve() == paramdoc.DEFAULT_CONFIG else str(path)
    if args.markdown:
        write_atomic(args.markdown, paramdoc.markdown(registry, source))
    if args.parm:
        write_atomic(args.parm, paramdoc.parm(registry, source))
    if not (args.markdown or args.parm):
        print(paramdoc.markdown(registry, source), end="")
    return 0


def _cmd_reference(args: argparse.Namespace) -> int:
    from firmware_py.tools import reference
    for path in reference.write(args.out):
        print(path)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from firmware_py.hil.studies import bench
    if args.what == "sim":
        out = bench.run(args.scenario or bench.DEFAULT_SCENARIO, repeat=args.repeat)
    elif args.what == "codecs":
        out = bench.codecs()
    elif args.what == "nav":
        out = bench.nav()
    elif args.what == "link":
        out = bench.link()
    elif args.what == "runtime":
        out = bench.runtime()
    elif args.what == "replay":
        out = bench.replay_speed()
    else:
        out = bench.riccati(args.scenario or bench.RICCATI_SCENARIO)
    if args.json:
        _write_json(args.json, out)
    print(json.dumps(out, indent=2))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse's parser with the project's error prefix (``firmware_py.ERROR_PREFIX``); its
    subcommands' parsers are of the same class."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        self.exit(2, f"{ERROR_PREFIX} {self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from firmware_py.drivers.registry import DECODERS
    parser = _Parser(prog="python -m firmware_py", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"firmware_py {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    # parsed by the base-station tool itself (main hands it its arguments): listed here for --help
    sub.add_parser("gcs", help="the base-station tool (python -m firmware_py gcs -h)", add_help=False)

    p = sub.add_parser("sim", help="run a scenario, print its summary (and write its result)",
                       description="example: python -m firmware_py sim thesis-fullstack --report out/demo")
    p.add_argument("scenario", help="a scenario file, or a shipped scenario by name (thesis-sec5, thesis-fullstack, ...)")
    p.add_argument("--result", help="result JSON to write")
    p.add_argument("--controller", help="fly every follower with this controller "
                                                                   "(its default gains) instead of the scenario's")
    p.add_argument("--report", metavar="DIR", help="a report folder: result.json, summary.md, plots/, tlogs/, log/")
    p.add_argument("--plots", help="directory for the thesis-figure plots")
    p.add_argument("--realtime", action="store_true",
                   help="pace the run to the wall clock (watch and tune it live from a base station)")
    p.add_argument("--tlogs", metavar="DIR", help="write each robot's MAVLink telemetry log (DIR/NAME.tlog, the base-station link DIR/NAME.gcs.tlog)")
    p.add_argument("--record", metavar="DIR", help="write each robot's recorder log (full-stack HIL)")
    p.add_argument("--run-dir", metavar="DIR",
                   help="realtime full-stack HIL: the robots' configs, ptys, logs and summaries (default: a temp dir)")
    p.add_argument("--live", action="store_true",
                   help="serve the fleet to Foxglove over its WebSocket protocol as the run goes (the [live] extra)")
    p.add_argument("--live-host", default="127.0.0.1", help="with --live: the address to serve on")
    p.add_argument("--live-port", type=int, default=8765, help="with --live: the port (0: any free one)")
    p.add_argument("--live-speed", type=float, default=1.0,
                   help="with --live: the pace, times real time (1: as it happens; 0: as fast as it goes)")
    p.add_argument("--commission", action="store_true",
                   help="commission every robot in its world first (as the scenario's [commissioning] table asks), "
                        "then fly the formation with what each found")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("run", help="the robot's runtime (what the systemd unit starts)",
                       description="example: python -m firmware_py run --config /etc/firmware_py/robot.toml")
    p.add_argument("--config", required=True, help="the robot's TOML (deploy/robot.toml is the thesis robot's)")
    p.add_argument("--duration", type=_positive_seconds, help="stop after this many seconds (default: until SIGTERM/SIGINT)")
    p.add_argument("--summary", help="write the loop statistics and counters here as JSON on exit")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("commission", help="commission the robot: drive its manoeuvres in an area, write what it found",
                       description="example: python -m firmware_py commission --config /etc/firmware_py/robot.toml "
                                   "--radius 40 --speed 4 (docs/commissioning.md)")
    p.add_argument("--config", help="the robot's TOML")
    p.add_argument("--radius", type=float, help="the area: a circle this many metres around the robot")
    p.add_argument("--speed", type=float, help="the speed cap, m/s")
    p.add_argument("--duration", type=_positive_seconds, help="stop after this many seconds at the latest")
    p.add_argument("--summary", help="write the loop statistics and the outcome here as JSON on exit")
    p.add_argument("--plots", metavar="REPORT", help="instead: plot a finished drive from its -report.json")
    p.add_argument("--out", help="with --plots: the folder (default: the report's)")
    p.set_defaults(func=_cmd_commission)

    p = sub.add_parser("replay", help="replay a recorder log through the runtime and compare its commands",
                       description="example: python -m firmware_py replay out/demo/log --robot f1 --result out/replay.json --param SDRE_ALPHA=2")
    p.add_argument("log", help="a log directory (sim --record DIR) or one of its segment files")
    p.add_argument("--robot", help="whose log, when the directory holds several")
    p.add_argument("--run", type=int, default=-1,
                   help="which run of the robot's runtime (a log holds every boot), as a Python index (default -1: "
                        "the last)")
    p.add_argument("--result", required=True, help="the replay's report (JSON) to write")
    p.add_argument("--param", action="append", metavar="NAME=VALUE", help="override a parameter (repeatable)")
    p.add_argument("--key-file", help="the fleet signing key of the recorded run, if not where the log says")
    p.add_argument("--through-plant", action="store_true",
                   help="closed loop: a simulated plant with the recorded sensor errors and leader stream")
    p.add_argument("--controller", help="with --through-plant: the formation controller to try instead; "
                                        "with --lead: the followers' controllers, comma-separated")
    p.add_argument("--lead", action="store_true",
                   help="the log's vehicle (an imported recording) leads two simulated full-stack followers")
    p.add_argument("--plots", help="with --through-plant: plots of the replayed formation")
    p.add_argument("--accept-damage", action="store_true",
                   help="with --through-plant: replay a log with records left out in its middle (refused by "
                        "default, exit 4: its figures would be read as a whole log's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("log", help="a recorder log: info, export (csv, tlog, raw bytes), plot, convert, recover",
                       description="examples: python -m firmware_py log info out/thesis-fullstack/log; "
                                   "python -m firmware_py log export LOG --robot f1 --raw mnav --out mnav.bin "
                                   "(then: dump mnav.bin --device mnav); "
                                   "python -m firmware_py log convert OLD_LOG --out NEW_LOG (a log of the "
                                   "version-1 format, .fwrec, to MCAP); python -m firmware_py log recover LOG --out DIR "
                                   "(torn or damaged segments rebuilt whole and indexed)")
    p.add_argument("action", choices=["info", "export", "plot", "convert", "recover"], help="what to do with the log")
    p.add_argument("log", help="a log directory (a fleet's: every robot in it) or one of its segment files")
    p.add_argument("--robot", help="only this robot's log, when the directory holds several")
    p.add_argument("--to", choices=["csv", "tlog"], default="csv", help="export: CSV per topic, or the MAVLink tlog")
    p.add_argument("--raw", metavar="PORT", help="export: one port's raw bytes (mnav, encoder, pwm, radio, gcs) as a file")
    p.add_argument("--direction", choices=["in", "out"], default="in",
                   help="with --raw: what the device sent (in, default: what dump decodes) or the robot sent")
    p.add_argument("--out", help="export/plot: output directory (csv, plot) or file (tlog, raw); "
                                 "for a fleet's folder a directory for every robot's; convert: the new log's directory; "
                                 "recover: where the rebuilt segments go")
    p.add_argument("--json", help="info, recover: also write it as JSON")
    p.set_defaults(func=_cmd_log)

    p = sub.add_parser("faults", help="the fault matrix: every shipped fault for every controller",
                       description="example: python -m firmware_py faults --quick --controller sdre")
    p.add_argument("--controller", action="append", help="only these controllers (repeatable)")
    p.add_argument("--quick", action="store_true", help="the rows CI runs")
    p.add_argument("--workers", type=int, help="processes (default: every core)")
    p.add_argument("--json", help="write the rows as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_faults)

    p = sub.add_parser("import", help="a real recording as a recorder log, in the devices' byte formats",
                       description="example: python -m firmware_py import comma2k19 out/comma-log")
    p.add_argument("kind", choices=["comma2k19", "f1tenth"], help="the recording's kind")
    p.add_argument("out", help="directory for the log")
    p.add_argument("--dataset", help="f1tenth: DS1..DS5 (default DS1)")
    p.add_argument("--path", help="the recording's directory (default: the recording shipped in hil/data/recordings)")
    p.add_argument("--replace", action="store_true", help="overwrite a log of the same robot already in OUT")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("compare", help="compare controllers on scenarios (markdown table)",
                       description="example: python -m firmware_py compare hil/scenarios/thesis-sec5.toml hil/scenarios/figure8.toml --plant single_track")
    p.add_argument("scenarios", nargs="+", help="scenario files (or shipped names)")
    p.add_argument("--controller", action="append", help="controller to run every follower with (repeatable)")
    p.add_argument("--own", action="store_true", help="each scenario with the controllers it names (one column)")
    p.add_argument("--workers", type=int, default=1, help="runs at once, each in its own process (default 1)")
    p.add_argument("--plant", action="append", help="run every scenario on this plant model instead of its own "
                                                    "([plant] model: thesis, single_track; repeatable)")
    p.add_argument("--json", help="also write the rows as JSON")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("results", help="run the studies behind the docs' result tables and render the tables",
                       description="example: python -m firmware_py results --quick (the one-process demo and the "
                                   "thesis scenarios; without --quick every entry, over an hour: --list says how long "
                                   "each takes)")
    p.add_argument("names", nargs="*", metavar="NAME", help="the entries to run (default: every one; see --list)")
    p.add_argument("--quick", action="store_true", help="only the fast, deterministic entries")
    p.add_argument("--render-only", action="store_true", help="render the tables from the records kept beside them (docs/results/NAME.json)")
    p.add_argument("--list", action="store_true", help="list the entries, how long each takes, which to run alone")
    p.set_defaults(func=_cmd_results)

    p = sub.add_parser("tune", help="search a controller's gains over scenarios (CMA-ES, resumable)",
                       description="example: python -m firmware_py tune hil/tuning/lyapunov_nn-thesis.toml --controller lyapunov_nn --generations 10 --out gains.toml")
    p.add_argument("scenarios", nargs="+", help="the scenarios the gains are scored on")
    p.add_argument("--controller", required=True, help="whose gains to search")
    p.add_argument("--params", help="comma-separated gains to tune (default: the controller's search space)")
    p.add_argument("--generations", type=int, default=10, help="CMA-ES generations (default 10)")
    p.add_argument("--popsize", type=int, help="candidates per generation (default: CMA-ES's)")
    p.add_argument("--seed", type=int, default=1, help="the search's random seed")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: every core)")
    p.add_argument("--state", help="checkpoint to resume from (default: out/tune-CONTROLLER.state)")
    p.add_argument("--out", help="TOML of the tuned gains (default: out/tuned-CONTROLLER.toml)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("campaign", help="robustness campaign: a grid or Monte Carlo over scenario parameters",
                       description="example: python -m firmware_py campaign hil/campaigns/robustness.toml --workers 2 --json out/campaign.json")
    p.add_argument("campaign", help="the campaign file (hil/campaigns/robustness.toml)")
    p.add_argument("--workers", type=int, help="local process pool size (default: every core)")
    p.add_argument("--scheduler", help="run on a Dask distributed cluster instead, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--json", help="write every row and the summary as JSON")
    p.add_argument("--plots", help="directory for the campaign's plots")
    p.add_argument("--max-samples", type=int, help="run only the first N samples (the same draws)")
    p.add_argument("--robot", action="append", metavar="TABLE.KEY=VALUE",
                   help="set a key of every robot's config, e.g. vehicle.identify_actuation=true (repeatable)")
    p.add_argument("--untold", action="store_true",
                   help="fly the robots on their shipped configuration: no commissioning, whatever the campaign says")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_campaign)

    p = sub.add_parser("estimate", help="run the navigation filter over a real recording and score it",
                       description="example: python -m firmware_py estimate hil/data/recordings/comma2k19-example --format comma2k19 --result out/est.json")
    p.add_argument("dataset", help="the recording's directory")
    p.add_argument("--format", required=True, choices=["comma2k19", "f1tenth"], help="the recording's kind")
    p.add_argument("--result", required=True, help="the scores (JSON) to write")
    p.add_argument("--gps-outage", help="START,DURATION in seconds from the start: drop the fixes inside")
    p.add_argument("--plots", help="directory for the track and error plots")
    p.set_defaults(func=_cmd_estimate)

    p = sub.add_parser("params", help="the parameter reference (markdown) and a defaults .parm of a robot config",
                       description="example: python -m firmware_py params --markdown docs/parameters.md "
                                   "--parm deploy/robot.parm")
    p.add_argument("--config", help="the robot's TOML (default: deploy/robot.toml)")
    p.add_argument("--markdown", metavar="OUT", help="write the reference here")
    p.add_argument("--parm", metavar="OUT", help="write the defaults as NAME,VALUE lines (MAVProxy's param load)")
    p.set_defaults(func=_cmd_params)

    p = sub.add_parser("reference", help="the references of the robot config and scenario formats (markdown)",
                       description="example: python -m firmware_py reference --out docs")
    p.add_argument("--out", default="docs", help="directory for robot-config.md and scenario-format.md (default docs)")
    p.set_defaults(func=_cmd_reference)

    p = sub.add_parser("dump", help="decode a raw byte capture of a device, one JSON object per frame",
                       description="example: python -m firmware_py dump mnav.bin --device mnav --format text")
    p.add_argument("file", help="the raw bytes (e.g. from log export --raw PORT)")
    p.add_argument("--device", required=True, help=" | ".join(DECODERS))
    p.add_argument("--format", choices=["jsonl", "text"], default="jsonl", help="one JSON object per frame, or text")
    p.add_argument("--chunk", type=_positive_int, default=4096, help="bytes fed to the decoder at a time")
    p.set_defaults(func=_cmd_dump)

    p = sub.add_parser("bench", help="benchmarks",
                       description="example: python -m firmware_py bench runtime --json out/bench-runtime.json")
    p.add_argument("what", choices=["sim", "riccati", "codecs", "nav", "link", "runtime", "replay"], help="which benchmark")
    p.add_argument("--scenario", help="scenario file (default: the thesis section 5 scenario)")
    p.add_argument("--repeat", type=int, default=3, help="bench sim: repetitions (default 3)")
    p.add_argument("--json", help="write the figures as JSON")
    p.set_defaults(func=_cmd_bench)
    return parser


def _positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    from firmware_py.kernel.tables import TableError
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["gcs"]:                      # the base-station tool parses its own options
        return _cmd_gcs(argv[1:])
    args = build_parser().parse_args(argv)
    for option in OUTPUT_FILES:                 # every file a command writes: checked before it runs
        why = _writable(f"--{option}", getattr(args, option, None))
        if why is not None:
            print(f"{ERROR_PREFIX} {why}", file=sys.stderr)
            return 2
    try:
        return args.func(args)
    except (TableError, ValueError) as exc:
        print(f"{ERROR_PREFIX} {exc}", file=sys.stderr)
        return getattr(exc, "exit_status", 2)          # a refusal with its own status (a damaged log: 4)
    except BrokenPipeError:
        # the reader went away (``dump ... | head``): what it did not read is not an error; the
        # interpreter's own flush of stdout at exit must not raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return 130
    except OSError as exc:             # a file or folder named on the command line (or in one)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{ERROR_PREFIX} {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = EXTRA_OF.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        print(f"{ERROR_PREFIX} {argv[0]} needs {exc.name}, which a robot's install leaves out: "
              f"pip install 'firmware_py[{extra}]'", file=sys.stderr)
        return 2


# the packages of pyproject's extras, by the extra that brings them (a robot installs none)
EXTRA_OF = {"pymap3d": "hil", "scipy": "hil", "filterpy": "hil", "matplotlib": "hil", "threadpoolctl": "hil", "tqdm": "hil",
            "tomli_w": "hil", "vehiclemodels": "hil", "cma": "tools", "distributed": "tools", "foxglove": "live",
            "osqp": "mpc"}
