"""The ``skyherd`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cmd_simulate(args: argparse.Namespace) -> int:
    from skyherd.sim.scenario import load

    from .simulation import simulate

    sc = load(args.scenario)
    avoidance = False if args.no_avoidance else None
    progress = not args.json and sys.stderr.isatty()
    result = simulate(sc, avoidance=avoidance, seed=args.seed, progress=progress)
    if args.plot:
        from .plot import plot_run

        # The paper's figures compare avoidance on and off; plot the other case alongside.
        other = simulate(sc, avoidance=not result.avoidance, seed=args.seed, progress=progress)
        path = plot_run(result, args.plot, compare=other)
        if not args.json:
            print(f"plot written to {path}", file=sys.stderr)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(_format_summary(summary))
    return 0


def _format_summary(s: dict) -> str:
    conv = "never" if s["converged_s"] is None else f"{s['converged_s']:.2f} s"
    lines = [
        f"scenario          {s['scenario']} ({s['robots']} robots, avoidance {'on' if s['avoidance'] else 'off'}, "
        f"seed {s['seed']})",
        f"formation error   {s['formation_error_m']:.4f} m (RMS after best rigid alignment)",
        f"converged         {conv} (error <= {s['tolerance_m']} m from then on)",
        f"min distance      {s['min_distance_m']:.3f} m (safety radius {s['safety_radius_m']} m)",
        f"collisions        {s['collisions']}",
        f"path length       {', '.join(f'{x:.1f}' for x in s['path_length_m'])} m",
        f"time              {s['sim_s']:.1f} s simulated in {s['wall_s']:.2f} s wall "
        f"({s['speedup']:.0f}x real time)",
    ]
    return "\n".join(lines)


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import bench_controller

    rows = bench_controller()
    if args.json:
        print(json.dumps(rows))
        return 0
    print("one controller tick (fit + goals + control + avoidance) vs cv2.estimateAffinePartial2D(LMEDS)")
    print(f"{'robots':>7} {'tick_us':>10} {'cv2_us':>10} {'ratio':>7} {'pairs<r0':>9}")
    for r in rows:
        print(f"{r['robots']:>7} {r['tick_us']:>10.1f} {r['cv2_us']:>10.1f} {r['ratio']:>7.2f} {r['pairs_in_range']:>9}")
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from skyherd.sim.scenario import builtin_names, load

    for name in builtin_names():
        print(f"{name:10s} {load(name).description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="skyherd", description="Drive ground robots into a formation given by "
                                     "one image, seen by a flying camera.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="run a scenario headless, faster than real time, and report")
    p.add_argument("scenario", help="a built-in scenario name (see `skyherd scenarios`) or a .toml path")
    p.add_argument("--no-avoidance", action="store_true", help="switch the collision-avoidance term off")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="FILE.png", help="write a figure like the paper's Figs. 5-6")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("bench", help="benchmarks")
    p.add_argument("what", choices=["controller"], help="controller: one tick vs OpenCV's estimator")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    from skyherd.sim.scenario import ScenarioError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"skyherd: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
