"""``microgeo bench [NAME] [--json]``: run the benchmarks and print their figures."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time

from microgeo.bench import NAMES as _NAMES

NAMES = (*_NAMES, "scan")  # microgeo/bench/scan.py


def _machine() -> dict:
    return {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform()}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run the benchmarks", description=__doc__)
    p.add_argument("name", nargs="?", choices=NAMES, help="one benchmark (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke run, not the goals)")
    p.add_argument("--out", default=None, help="folder for the benchmark's outputs")
    for name in NAMES:  # each benchmark's own options
        try:
            mod = importlib.import_module(f"microgeo.bench.{name}")
        except ModuleNotFoundError:
            continue
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = [args.name] if args.name else list(NAMES)
    results = {"machine": _machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    for name in names:
        try:
            mod = importlib.import_module(f"microgeo.bench.{name}")
        except ModuleNotFoundError as exc:
            results[name] = {"error": f"benchmark not available: {exc}"}
            continue
        t0 = time.perf_counter()
        results[name] = mod.run(args)
        results[name].setdefault("wall_s", round(time.perf_counter() - t0, 3))
        if not args.json:
            print(f"== {name}", file=sys.stderr)
            print(json.dumps(results[name], indent=2), file=sys.stderr)
    if args.json:
        print(json.dumps(results, indent=2))
    return 0
