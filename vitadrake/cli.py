"""The ``vitadrake`` command line."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vitadrake", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="time the feasibility check and the refinement on seeded cases")
    bench.add_argument("--output", help="write the figures as JSON to this file")
    bench.add_argument("--cases", type=int, default=60, help="number of seeded cases (default 60)")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--starts", type=int, default=200, help="robustness starts (default 200)")
    sub.add_parser("virtual-hand", add_help=False,
                   help="serve a virtual PSYONIC Ability Hand on a new pseudo-terminal (prints its path first)")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["virtual-hand"]:
        from vitadrake.hardware.virtual_hand import main as virtual_hand_main

        return virtual_hand_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "bench":
        from vitadrake.eval.bench import run_bench

        return run_bench(output=args.output, n_cases=args.cases, seed=args.seed, starts=args.starts)
    return 2


if __name__ == "__main__":
    sys.exit(main())
