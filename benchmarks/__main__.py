"""Run the benchmarks and print their tables: python -m benchmarks [--quick] [NAME ...]."""

from __future__ import annotations

import argparse
import importlib
import sys
import time

BENCHES = (
    "bench_icp",
    "bench_tps",
    "bench_pipeline",
    "bench_scaling",
    "bench_editor",
    "bench_batch",
    "bench_landmarks",
    "bench_volume",
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks")
    ap.add_argument("names", nargs="*", help=f"subset of {', '.join(BENCHES)}")
    ap.add_argument("--quick", action="store_true", help="small sizes, fewer trials")
    args = ap.parse_args(argv)
    names = args.names or list(BENCHES)
    for name in names:
        try:
            mod = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as exc:
            print(f"## {name}: not available ({exc})\n")
            continue
        t0 = time.perf_counter()
        print(f"## {name}\n")
        sys.stdout.flush()
        print(mod.run(quick=args.quick))
        print(f"\n({name}: {time.perf_counter() - t0:.0f} s)\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
