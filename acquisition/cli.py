"""The ``scan2model`` command line (DESIGN.md §6)."""

from __future__ import annotations

import argparse
import sys

from fitting import FitError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scan2model", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    fit = sub.add_parser("fit", help="fit surfaces with geometric relations to a labelled cloud")
    fit.add_argument("cloud", help="point cloud open3d reads: PLY, PCD, XYZ, PTS")
    fit.add_argument("--labels", help=".npy with one integer label per point (-1: unassigned); "
                     "default: the PLY's own 'label' property")
    fit.add_argument("--constraints", help="constraint TOML (surface types and relations)")
    fit.add_argument("--no-discover", action="store_true",
                     help="do not add relations found in the data (only the given ones)")
    fit.add_argument("--out", default="model.json", help="model file to write (default model.json)")
    fit.add_argument("--units", choices=["mm", "m"], default="mm", help="units of the cloud file")
    fit.add_argument("--solver", choices=["slsqp", "penalty"], default="slsqp",
                     help="exact constrained solve (default) or the paper's penalty method")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "fit":
            from .fit_command import run_fit

            result = run_fit(args.cloud, args.labels, args.constraints, args.out, args.units,
                             args.solver, discover=not args.no_discover)
            print(f"{len(result['surfaces'])} surfaces, {len(result['constraints'])} constraints, "
                  f"rms {result['fit']['rms']:.4f} mm, solved in {result['fit']['seconds']:.2f} s"
                  f" -> {args.out}")
    except FitError as exc:
        print(f"scan2model {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
