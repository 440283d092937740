"""scan2model: scan a part on a turntable with a depth camera and model it as surfaces (planes,
cylinders, spheres, cones) with the geometric relations between them; or model a point cloud
from elsewhere (``fit``)."""

from __future__ import annotations

import argparse
import gc
import os
import sys
from pathlib import Path

# The fitter's matrices are small (tens of parameters): a second BLAS thread gains nothing
# measurable (discovery on a 20-surface model 0.48 s with two, 0.52 s with one, on two cores),
# and a scan's model worker then leaves the other core to the capture. Set before numpy loads
# OpenBLAS; a user's own OPENBLAS_NUM_THREADS wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from fitting import FitError  # noqa: E402

from .data_files import DEFAULT_CONFIG, read_json, read_toml  # noqa: E402
from .errors import StationError  # noqa: E402

__all__ = ["command", "main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scan2model", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    fit = sub.add_parser("fit", help="fit surfaces with geometric relations to a labelled cloud")
    fit.add_argument("cloud", help="point cloud: PLY, PCD, XYZ, XYZN (with normals), PTS, E57, "
                     "LAS or LAZ")
    fit.add_argument("--labels", metavar="FILE.npy|none|file",
                     help=".npy with one integer label per point of the file (-1: unassigned); "
                          "'none' to segment the cloud; 'file' for the file's own 'label' field "
                          "(PLY, PCD), one surface per label; default: that field when it has "
                          "one whose labels each lie on one surface (not labels per object), "
                          "else the cloud is segmented")
    fit.add_argument("--constraints", help="constraint TOML (surface types and relations)")
    fit.add_argument("--no-discover", action="store_true",
                     help="do not add relations found in the data (only the given ones)")
    fit.add_argument("--out", default="model.json", help="model file to write (default model.json)")
    fit.add_argument("--labels-out", metavar="FILE.npy|FILE.ply",
                     help="write which surface each point went to: .npy (one label per point of "
                          "the file, -1 unassigned) or .ply (the points with a 'label' property)")
    fit.add_argument("--report", metavar="FILE.html",
                     help="write a report: surfaces coloured, deviation map, residuals, relations")
    fit.add_argument("--units", choices=["mm", "cm", "m"],
                     help="unit of the cloud file, over what the file says; default: the file's "
                          "own (E57 and LAS: metres; a PLY 'comment units ...'), else millimetres "
                          "if the cloud is plausible in millimetres")
    fit.add_argument("--quiet", action="store_true", help="no progress output")
    fit.add_argument("--solver", choices=["slsqp", "penalty"], default="slsqp",
                     help="exact constrained solve (default) or the paper's penalty method")
    fit.add_argument("--sensor", metavar="FILE.toml",
                     help="sensor profile: the sensor's systematic error per surface "
                          "([systematic] surface_mm, surface_deg, depth_scale, lateral_scale), "
                          "added to the statistical error in every std and test; optionally a "
                          "correction of the cloud ([calibration] lateral_scale: x, y × it, for "
                          "a cloud deprojected with another focal length than its camera's)")
    fit.add_argument("--systematic-mm", type=float, metavar="MM",
                     help="systematic error of a surface's position (1σ, mm; over the profile's)")
    fit.add_argument("--systematic-deg", type=float, metavar="DEG",
                     help="systematic error of a surface's direction (1σ, degrees; over the "
                          "profile's). Without these and --sensor the stds are statistical only")
    prof = sub.add_parser("sensor-profile", help="measure a depth sensor's profile (lateral "
                          "scale, systematic tilt per surface) on its clouds of boxes, for fit "
                          "--sensor")
    prof.add_argument("clouds", nargs="+", help="clouds of square-cornered boxes (on a floor or "
                      "table) as the sensor gave them, in its camera frame; formats as for fit")
    prof.add_argument("--out", default="sensor.toml",
                      help="profile TOML to write (default sensor.toml)")
    prof.add_argument("--name", help="the sensor's name in the profile (default: the clouds')")
    prof.add_argument("--units", choices=["mm", "cm", "m"], help="unit of the cloud files, as for fit")
    prof.add_argument("--no-lateral-scale", action="store_true",
                      help="do not seek a lateral scale (a cloud not in its camera's frame, or "
                           "a camera whose focal length is known right)")
    prof.add_argument("--quiet", action="store_true", help="no progress output")
    scan = sub.add_parser("scan", help="scan the part on the table into a session")
    scan.add_argument("--config", help="station config (default config/sim.toml)")
    scan.add_argument("--part", help="simulated part: library name or mesh file")
    scan.add_argument("--out", help="session directory to create (default scans/scan-<time>)")
    scan.add_argument("--resume", help="continue the session in this directory")
    scan.add_argument("--capture-only", action="store_true",
                      help="capture the first sweep into the session and stop; model it later "
                           "with --resume")
    scan.add_argument("--repeat", type=int, help="scan N parts in a row, each in its own session "
                      "under --out (on the sim: --part a,b,c cycles through parts)")
    scan.add_argument("--view", nargs="?", const="spawn", metavar="spawn|serve|FILE.rrd",
                      help="show the growing cloud and surfaces live in Rerun (optional extra "
                           "scan2model[view]): spawn a viewer (default), serve to one, or record")
    refit = sub.add_parser("refit", help="re-model stored sessions with the current code and "
                           "settings (Dask: this machine's cores or a cluster)")
    refit.add_argument("sessions", nargs="+", metavar="SESSION_OR_GLOB",
                       help="session directories, or globs of them (quote them: 'scans/*'); "
                            "or fsspec URLs of sessions in object storage (s3://bucket/scans/*)")
    refit.add_argument("--out", required=True,
                       help="where each session's results go (OUT/<session name>/), with "
                            "refit.json and refit.csv; a refit run again skips what is done")
    refit.add_argument("--config", help="settings to model with (default: each session's own "
                       "config); a calibration file it names replaces the sessions' calibration")
    refit.add_argument("--registration", choices=["keep", "redo"], default="keep",
                       help="keep each session's registration (default) or register its views "
                            "again")
    refit.add_argument("--scheduler", metavar="ADDRESS",
                       help="a Dask scheduler (tcp://host:8786) whose workers have the package "
                            "and the sessions' storage; default: a local cluster")
    refit.add_argument("--workers", type=int, help="local worker processes (default: one per "
                       "core; 0: in this process, no Dask)")
    report = sub.add_parser("report", help="write a session's report.html again from its files")
    report.add_argument("session", help="session directory (with model.json and merged.ply)")
    cal = sub.add_parser("calibrate", help="find the turntable axis from a scan of any rigid object")
    cal.add_argument("--config", help="station config (default config/sim.toml)")
    cal.add_argument("--part", help="simulated part to calibrate with")
    table = sub.add_parser("table", help="turntable bring-up: status, move, home, zero, ...")
    table.add_argument("--port", help="device path, 'auto' or 'sim' (default: from the config)")
    table.add_argument("--config", help="station config (default config/sim.toml)")
    table.add_argument("action", choices=["status", "move", "home", "zero", "unlock", "reset",
                                          "check-steps"])
    table.add_argument("angle", nargs="?", type=float, help="target angle, degrees (move)")
    table.add_argument("--relative", action="store_true", help="move by ANGLE from here")
    table.add_argument("--feed", type=float, help="deg/min (capped at the firmware's $110)")
    camera = sub.add_parser("camera", help="camera bring-up: info, snapshot")
    camera.add_argument("--backend", choices=["depthai", "sim"], help="default: from the config")
    camera.add_argument("--config", help="station config (default config/sim.toml)")
    camera.add_argument("action", choices=["info", "snapshot"])
    camera.add_argument("out", nargs="?", default="snapshot.png", help="PNG to write (snapshot)")
    sim = sub.add_parser("sim", help="the simulated bench")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    serve = sim_sub.add_parser("serve", help="run the simulated GRBL turntable on a pty and print its path")
    serve.add_argument("--part", help="library part name or mesh file on the platter")
    serve.add_argument("--config", default=None, help="station config (default config/sim.toml)")
    serve.add_argument("--link", help="also keep this path as a symlink to the pty")
    serve.add_argument("--seconds", type=float, default=None, help=argparse.SUPPRESS)
    return parser


def _before_after(row: dict, what: str) -> str:
    before, after = row.get(f"{what}_before"), row.get(f"{what}_after")
    return "" if after is None else f"{'–' if before is None else before}→{after}"


def _opens_an_oak_d(args: argparse.Namespace) -> bool:
    """Whether the command may open an OAK-D on USB: ``camera --backend depthai``, or a scan,
    calibration or camera command whose config (a resumed scan's: its session's) names the
    depthai backend; True where that cannot be read (the command then says why itself)."""
    if args.command not in ("scan", "calibrate", "camera"):
        return False
    if getattr(args, "backend", None):
        return args.backend == "depthai"
    try:
        path = args.config
        if getattr(args, "resume", None):
            path = read_json(Path(args.resume) / "manifest.json", ValueError)["config"]["source"]
        table = read_toml(path or DEFAULT_CONFIG, ValueError)
        return table.get("camera", {}).get("backend", "sim") == "depthai"
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return True


def _open_table(config_path: str | None, part: str | None):
    """The turntable of the scan's config, opened and homing
    (:func:`acquisition.devices.open_table`)."""
    from .config import load_config
    from .devices import open_table

    return open_table(load_config(config_path), part)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not _opens_an_oak_d(args):
        # depthai warns as it loads that USB is unavailable (always, in a container); a command
        # that opens no OAK-D (the sim's camera makes genuine depthai frames) has no use for it.
        # A user's own DEPTHAI_LEVEL wins.
        os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        if args.command == "fit":
            from .fit_command import run_fit, summary_lines
            from .sensor_profile import fit_systematic, read_lateral_scale

            result = run_fit(args.cloud, args.labels, args.constraints, args.out, args.units,
                             args.solver, discover=not args.no_discover,
                             progress="quiet" if args.quiet else None,
                             labels_out=args.labels_out, report=args.report,
                             systematic=fit_systematic(args.sensor, args.systematic_mm,
                                                       args.systematic_deg),
                             lateral_scale=read_lateral_scale(args.sensor))
            print(f"{len(result['surfaces'])} surfaces, {len(result['constraints'])} constraints, "
                  f"rms {result['fit']['rms']:.4f} mm, solved in {result['fit']['seconds']:.2f} s"
                  f" -> {args.out}")
            print("\n".join(summary_lines(result)))
            if result["error_model"]["statistical_only"]:
                print("note: no sensor profile given: the stds are statistical only "
                      "(--sensor FILE.toml or --systematic-mm/--systematic-deg adds the "
                      "sensor's systematic error)")
        elif args.command == "sensor-profile":
            from .profile_command import run_sensor_profile

            m = run_sensor_profile(args.clouds, args.out, args.name, args.units,
                                   not args.no_lateral_scale, "quiet" if args.quiet else None)
            sought = ("" if m.best_scale is None else
                      f" (the best, {m.best_scale:.4f} ± {m.scale_std:.4f}, "
                      + ("applied)" if m.lateral_scale != 1.0 else "not told from 1)"))
            print(f"{len(m.misses_deg)} pairs of faces of {m.faces} in {m.clouds} clouds: off "
                  f"square by RMS {m.given_rms_deg:.2f}° as given, {m.rms_deg:.2f}° at lateral "
                  f"scale {m.lateral_scale:.4f}{sought}; surface_deg {m.surface_deg:.2f}° -> "
                  f"{args.out}")
        elif args.command == "scan":
            # a new scan opens the table first: it homes (seconds) while the scan's modules load
            table = None if args.resume or args.repeat else _open_table(args.config, args.part)
            from .scan import run_scan

            if args.repeat:
                from .scan import run_batch

                rows = run_batch(args.config, args.out, args.repeat,
                                 args.part.split(",") if args.part else None)
                print(f"{'session':<40} {'part':<18} {'status':<9} {'views':>5} {'surf':>4} "
                      f"{'rel':>4} {'worst std mm':>12} {'time s':>7}")
                for r in rows:
                    print(f"{r['session']:<40} {str(r['part']):<18} {r['status']:<9} "
                          f"{str(r.get('views', '')):>5} {str(r.get('surfaces', '')):>4} "
                          f"{str(r.get('relations', '')):>4} {r.get('worst_std_mm') or 0:>12.4f} "
                          f"{r['seconds']:>7.1f}  {r.get('error', r.get('stop_reason', ''))}")
                return 0 if all(r["status"] == "complete" for r in rows) else 1
            session = run_scan(args.config, args.out, args.resume, args.part, view=args.view,
                               capture_only=args.capture_only, table=table)
            print(f"session {session.path}: {session.manifest['status']} "
                  f"({session.manifest['runs'][-1]['reason']})")
            if session.manifest["status"] == "complete":
                print(f"model: {session.path / 'model.json'}, report: {session.path / 'report.html'}, "
                      f"CAD: {session.path / 'model.step'}, mesh: {session.path / 'model.stl'}")
        elif args.command == "refit":
            from .refit import refit

            rows = refit(args.sessions, args.out, args.config, args.registration, args.scheduler,
                         args.workers)
            print(f"{'session':<32} {'status':<11} {'s':>6} {'surfaces':>9} {'relations':>9} "
                  f"{'+rel':>4} {'-rel':>4} {'largest change':>22}")
            for r in rows:
                change = (f"{r['largest_change_sigma']:.2f} σ {r['largest_change']}"
                          if r.get("largest_change") else "")
                print(f"{r['session']:<32} {r['status']:<11} {r.get('seconds', 0):>6.1f} "
                      f"{_before_after(r, 'surfaces'):>9} {_before_after(r, 'relations'):>9} "
                      f"{len(r.get('added', [])):>4} {len(r.get('dropped', [])):>4} {change:>22}"
                      + (f"  {r['error']}" if r.get("error") else ""))
            print(f"summary: {args.out}/refit.json, {args.out}/refit.csv")
            return 0 if all(r["status"] != "failed" for r in rows) else 1
        elif args.command == "report":
            from .station import rewrite_report

            print(f"report: {rewrite_report(args.session)}")
        elif args.command == "calibrate":
            from .calibrate_command import run_calibration

            c = run_calibration(args.config, args.part)
            print(f"turntable axis: direction {c.axis_std_deg:.3f}° (1σ), position "
                  f"{c.point_std_mm:.3f} mm (1σ), angle scale {c.angle_scale:.4f} (measured "
                  f"{c.angle_scale_measured:.5f} ± {c.scale_std:.5f}), "
                  f"{c.views} views")
        elif args.command in ("table", "camera"):
            from .bringup import camera_command, table_command
            from .config import load_config

            config = load_config(args.config)
            if args.command == "table":
                table_command(config, args.action, args.port, args.angle, args.relative, args.feed)
            else:
                camera_command(config, args.action, args.backend, args.out)
        elif args.command == "sim":
            from .sim_command import serve

            from .config import load_config

            serve(load_config(args.config).sim, part=args.part, link=args.link,
                  duration_s=args.seconds)
    except (FitError, ValueError, StationError) as exc:
        print(f"scan2model {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"scan2model {args.command}: stopped by the user (Ctrl-C); what was captured is "
              "kept (a scan continues with --resume DIR)", file=sys.stderr)
        return 130
    except OSError as exc:          # a file a library read or wrote itself
        print(f"scan2model {args.command}: error: {exc.filename or 'a file'}: "
              f"{exc.strerror or exc}; check the disk and the path", file=sys.stderr)
        return 2
    return 0


def command() -> int:
    """The ``scan2model`` command: :func:`main`, then the process leaves without the interpreter's
    last garbage collection of everything the command made (about 1 s after a scan; the
    command has written and closed everything by then: its files, the devices, the figure
    process). A script that calls :func:`main` keeps its own garbage collector as it was."""
    code = main()
    gc.freeze()
    return code


if __name__ == "__main__":
    sys.exit(command())
