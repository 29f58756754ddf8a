"""`python launch.py drive`: closed-loop start-to-goal drives in synthetic worlds, three paired hazard modes."""

import argparse
import json
import pathlib
import sys
import time

from jtrav.errors import UsageError
from jtrav.rundir import Run


def _parser():
    p = argparse.ArgumentParser(
        prog="launch.py drive",
        description="Drive the rover side (jtrav/deploy: height map, cost map, ENav-like planner, ACE check) through "
                    "synthetic worlds, seeing them only through rendered NavCam stereo pairs. Every mission is driven "
                    "in each mode: geometry (no hazard), learned (the trained run's hazard), oracle (truth slip). "
                    "Prints a table (per mode and paired differences) and writes drive.json.")
    p.add_argument("--workdir", default=None,
                   help="trained run (jtrav.inference.Predictor.from_workdir); needed for the learned mode")
    p.add_argument("--worlds", type=int, default=20, help="number of missions, one synthetic world each (default 20)")
    p.add_argument("--seed", type=int, default=100, help="mission seed (default 100; docs/deploy.md says which seeds "
                                                        "tuned the parameters)")
    p.add_argument("--first", type=int, default=0, help="index of the first mission (default 0)")
    p.add_argument("--length", type=float, default=None, help="start-to-goal distance in metres (default 20; --quick 4)")
    p.add_argument("--modes", default=None, help="comma-separated subset of geometry,learned,oracle (default: all "
                                                   "three with --workdir, else geometry,oracle)")
    p.add_argument("--params", default=None, help="ENav parameter file (default: WORKDIR/enav_params.json when "
                   "--calibrate wrote one for that run, else jtrav/deploy/enav_params.json)")
    p.add_argument("--out", default=None, help="output folder for drive.json (default WORKDIR/drive, or ./drive)")
    p.add_argument("--figure", default=None, help="also write the figure of the first mission's cost maps and paths here")
    p.add_argument("--family", default="default",
                   help="mission family: default (the simulator's regions and routes), detour (the straight line climbs "
                        "sand that slips, below the tilt limit, with a firm way around; docs/deploy.md), or all "
                        "(both, each mission index once per family); default: default")
    p.add_argument("--vo-drift", nargs="?", const="0.01,0.02", default=None, metavar="LO,HI",
                   help="the pose the rover maps and plans with drifts from the truth by a seeded rate in [LO, HI] of the "
                        "distance driven (visual-odometry drift; without a value 0.01,0.02); default: the true pose")
    p.add_argument("--quick", action="store_true", help="tiny missions (4 m): a smoke test")
    p.add_argument("--verbose", action="store_true", help="a line per planning cycle")
    p.add_argument("--calibrate", action="store_true",
                   help="instead of driving: the learned_* hazard parameters quantile-mapped onto the oracle's on these "
                        "missions' images (--family's missions; run it on a tuning seed), printed and written with the "
                        "other parameters to WORKDIR/enav_params.json, which later drives with this --workdir use")
    p.add_argument("--learned-hazard", default="hazard", choices=("hazard", "q50"),
                   help="the learned mode's hazard image: the run's readout (hazard, the default: max(q90 - q10, q50) "
                        "for a quantile run) or its q50, the predicted median slip; each has its own calibration "
                        "(--calibrate writes WORKDIR/enav_params.json, or enav_params.q50.json)")
    p.add_argument("--agreement", action="store_true",
                   help="instead of driving: print how the learned hazard, and apart its q50 and q90 - q10, agree with "
                        "the oracle's slip pixel by pixel on images along these missions' start-goal lines (rho, "
                        "AUROC for slip > 0.2, by range; the hazard's cost threshold and maximum from the parameters)")
    return p


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    from jtrav import closed_loop as cl
    from jtrav.deploy import costmap

    modes = (args.modes.split(",") if args.modes else
             list(cl.MODES) if args.workdir else ["geometry", "oracle"])
    bad = [m for m in modes if m not in cl.MODES]
    if bad:
        raise UsageError(f"--modes: unknown mode {bad[0]!r}; modes are {','.join(cl.MODES)}")
    if "learned" in modes and not args.workdir:
        raise UsageError("--modes: the learned mode needs --workdir (a trained run)")
    if args.worlds < 1:
        raise UsageError(f"--worlds={args.worlds}: expected a positive number of missions")
    families = list(cl.FAMILIES) if args.family == "all" else [args.family]
    if any(f not in cl.FAMILIES for f in families):
        raise UsageError(f"--family: unknown family {args.family!r}; families are {','.join(cl.FAMILIES)},all")
    vo = None
    if args.vo_drift is not None:
        try:
            vo = tuple(float(v) for v in args.vo_drift.split(","))
            if len(vo) != 2 or not (0.0 <= vo[0] <= vo[1] < 1.0):
                raise ValueError
        except ValueError:
            raise UsageError(f"--vo-drift={args.vo_drift}: expected LO,HI with 0 <= LO <= HI < 1 "
                             f"(fractions of the distance driven)") from None
    length = args.length if args.length is not None else (4.0 if args.quick else 20.0)
    if not (1.0 < length <= 60.0):
        raise UsageError(f"--length={length}: expected a distance in (1, 60] metres")
    params_file = args.params
    own = Run(args.workdir).drive_params(args.learned_hazard) if args.workdir else None
    if params_file is None and own is not None and not args.calibrate and own.is_file():
        params_file = own                                          # the learned_* values calibrated for this run
    try:
        params = costmap.load_params(params_file)
    except ValueError as e:
        raise UsageError(f"--params: {e}") from None
    print(f"parameters: {params_file or costmap.PARAMS_FILE}", flush=True)
    predictor = None
    if "learned" in modes:
        wd = pathlib.Path(args.workdir)
        if not Run(wd).exists():
            print(f"launch.py drive: --workdir={wd}: no run.json (not a trained run)", file=sys.stderr)
            return 1
        from jtrav.inference import Predictor
        predictor = Predictor.from_workdir(wd)
        if args.learned_hazard == "q50":
            if predictor.run.get("readout") != "quantile":
                raise UsageError(f"--learned-hazard q50: the run {wd} has the {predictor.run.get('readout')!r} readout, "
                                 "not quantiles")
            predictor = cl.MedianSlip(predictor)
    if args.agreement:
        if predictor is None:
            raise UsageError("--agreement needs --workdir (a trained run)")
        missions = cl.draw_missions(args.seed, range(args.first, args.first + args.worlds), length_m=length,
                                    families=families)
        print(json.dumps(cl.readout_agreement(predictor, missions, params), indent=1))
        return 0
    if args.calibrate:
        if predictor is None:
            raise UsageError("--calibrate needs --workdir (a trained run)")
        cal = cl.calibrate_learned(predictor, args.seed, range(args.first, args.first + args.worlds), params, length_m=length,
                                   families=families)
        print(json.dumps(cal, indent=1))
        calibrated = params.replace(**{k: cal[k] for k in ("learned_avg_hazard_cost_threshold",    # validated
                                                           "learned_avg_hazard_cost_weight", "learned_max_global_avg_hazard")})
        doc = {"_doc": f"ENav parameters for the run {args.workdir}: those of {params_file or 'jtrav/deploy/enav_params.json'} with "
                       f"the learned_* keys from `launch.py drive --calibrate` (seed {args.seed}, missions "
                       f"{args.first}-{args.first + args.worlds - 1}, families {','.join(families)}, {cal['pixels']} pixels, "
                       f"learned hazard {args.learned_hazard}); "
                       "docs/deploy.md describes every key",
               "_calibration": cal, **vars(calibrated)}
        own.write_text(json.dumps(doc, indent=1) + "\n")
        extra = "" if args.learned_hazard == "hazard" else f" --learned-hazard {args.learned_hazard}"
        print(f"wrote {own} (drives with --workdir {args.workdir}{extra} use it unless --params says otherwise)")
        return 0
    out = pathlib.Path(args.out) if args.out else (pathlib.Path(args.workdir) / "drive" if args.workdir else pathlib.Path("drive"))
    out.mkdir(parents=True, exist_ok=True)
    preset = "default"        # the ci camera (160 x 120) puts ~1 stereo point in a 0.1 m cell: too few
    log = print if args.verbose else None
    records, t_start = [], time.time()
    fig_recs, fig_mission = {}, None
    not_drawn = []
    for fam in families:
        for i in range(args.first, args.first + args.worlds):
            try:
                mission = cl.make_mission(args.seed, i, length_m=length, preset=preset, family=fam)
            except cl.NoMission as e:           # a detour world the draws did not find: said, not hidden
                not_drawn.append(dict(family=fam, mission=i, reason=str(e)))
                print(f"{fam} mission {i}: not drawn ({e})", flush=True)
                continue
            first = i == args.first and fam == families[0]
            for m in modes:
                t0 = time.time()
                rec = cl.drive(mission, m, params, predictor=predictor, keep_maps=args.figure is not None and first, log=log,
                               vo_drift=vo)
                rec["wall_s"] = round(time.time() - t0, 2)
                if mission.detour is not None:
                    rec["detour"] = mission.detour
                if "_costmap" in rec:
                    fig_recs[m], fig_mission = rec, mission
                records.append({k: v for k, v in rec.items() if not k.startswith("_")})
                print(f"{fam} mission {i} ({mission.region}, {mission.route}) {m}: {rec['end']}, {rec['path_m']:.1f} m, "
                      f"mean slip {rec['mean_slip']:.3f}, {rec['high_slip_m']:.1f} m above {cl.HIGH_SLIP}, "
                      f"{rec['n_rock_contacts']} rock contacts ({rec['wall_s']:.0f} s)", flush=True)
            # the records so far, after every mission (a long run stopped early keeps what it drove)
            (out / "drive.partial.json").write_text(json.dumps(dict(seed=args.seed, missions=records), default=float))
    by_family = cl.summarize_families(records, modes)
    summary = by_family["all"]
    for fam in families + (["all"] if len(families) > 1 else []):
        if fam not in by_family:
            print(f"\nfamily {fam}: no missions")
            continue
        print(f"\nfamily {fam}:")
        print(cl.format_table([r for r in records if fam == "all" or r["family"] == fam], by_family[fam]))
    print()
    print(cl.format_missions(records))
    result = dict(seed=args.seed, first=args.first, worlds=args.worlds, length_m=length, modes=modes, preset=preset,
                  families=families, vo_drift=list(vo) if vo else None, summary_by_family=by_family, not_drawn=not_drawn,
                  workdir=args.workdir, params=dict(vars(params)), params_file=str(params_file or "jtrav/deploy/enav_params.json"),
                  wall_s=round(time.time() - t_start, 1), summary=summary, missions=records,
                  predictor=predictor.describe() if predictor is not None else None)
    (out / "drive.json").write_text(json.dumps(result, indent=1, default=float))
    print(f"\nwrote {out / 'drive.json'} ({result['wall_s']:.0f} s)")
    if args.figure and fig_recs:
        cl.figure(fig_mission, fig_recs, args.figure)
        print(f"wrote {args.figure}")
    return 0
