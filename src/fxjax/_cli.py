"""The `fxjax` console script. Subcommands register themselves in `SUBCOMMANDS`
(`name -> (add_arguments, run)`), so other modules (e.g. benchmarks) can add one."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

SUBCOMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None],
                             Callable[[argparse.Namespace], int], str]] = {}


def register_subcommand(name: str, add_arguments: Callable[[argparse.ArgumentParser], None],
                        run: Callable[[argparse.Namespace], int], help: str = "") -> None:
    """Adds `fxjax <name>`: `add_arguments(parser)` declares its options, `run(args)` runs
    it and returns an exit code."""
    SUBCOMMANDS[name] = (add_arguments, run, help)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _nonnegative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _reproduce_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--paths", type=_positive_int, default=50_000, metavar="N",
                        help="Monte Carlo paths per example (default: 50,000, as in the "
                             "paper; standard error about 1e-3)")
    parser.add_argument("--out", default="fxjax-reproduce", metavar="DIR",
                        help="output folder for example1.png, example2.png, table.md and "
                             "results.json (default: ./fxjax-reproduce)")
    parser.add_argument("--quick", action="store_true",
                        help="a fast smoke run: 2,000 paths, 101 report times, 20 sample "
                             "paths (overrides --paths, --times, --trajectories)")
    parser.add_argument("--times", type=_positive_int, default=401, metavar="K",
                        help="report times per example for the figures (default: 401)")
    parser.add_argument("--trajectories", type=_nonnegative_int, default=100, metavar="M",
                        help="sample paths drawn in the figures (default: 100, as in the "
                             "paper)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default: 0)")
    parser.add_argument("--dt", type=_positive_float, default=None,
                        help="Monte Carlo grid step (default: fxjax's default_dt, "
                             "0.05 / max|eig(A)|)")
    parser.add_argument("--chunk-size", type=_positive_int, default=8192, metavar="C",
                        help="paths simulated at once; bounds memory (default: 8192)")
    parser.add_argument("--examples", nargs="+", default=["example1", "example2"],
                        choices=["example1", "example2"], help="which examples to run")
    parser.add_argument("--float32", action="store_true",
                        help="compute in float32 (default: float64, which this command "
                             "turns on with jax_enable_x64; the library itself never does)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


QUICK = {"paths": 2000, "times": 101, "trajectories": 20}


def apply_quick(args: argparse.Namespace) -> argparse.Namespace:
    """`--quick` replaces the sizes by those of `QUICK`."""
    if args.quick:
        for name, value in QUICK.items():
            setattr(args, name, value)
    return args


def _reproduce(args: argparse.Namespace) -> int:
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    from ._reproduce import reproduce

    apply_quick(args)
    data = reproduce(args.out, num_paths=args.paths, seed=args.seed, num_times=args.times,
                     num_trajectories=min(args.trajectories, args.paths), dt=args.dt,
                     chunk_size=args.chunk_size, progress=not args.no_progress,
                     names=tuple(args.examples))
    with open(f"{args.out}/table.md") as f:
        print(f.read())
    print(f"wrote {', '.join(e['name'] + '.png' for e in data['examples'])}, table.md, "
          f"results.json to {args.out}/")
    return 0


register_subcommand(
    "reproduce", _reproduce_arguments, _reproduce,
    help="reproduce the paper's Examples 1 and 2 (Fig. 2/3, Table 1) against Monte Carlo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fxjax",
        description="First-excursion probabilities of stochastic linear systems "
                    "(Greytak & Hover 2011) in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (add_arguments, _, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return SUBCOMMANDS[args.command][1](args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
