#!/usr/bin/env python3
"""Run every benchmark module bench/bench_*.py, print its tables, write bench/results/latest.json.

A benchmark module exposes ``run() -> dict``. The dict is stored under the module's name in the JSON;
a value that is a list of dicts with the same keys (rows) is printed as a table, anything else as
``key: value``. ``python bench/run_all.py NAME ...`` runs only the named modules (``bench_`` optional).
Every ``bench/bench_*.py`` is found by its name (bench_view: the live view's frames per second and the
loop's latency with it open; docs/cli.md).
"""
from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import pathlib
import platform
import sys
import time
import traceback

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"


def discover(names: list[str]) -> list[pathlib.Path]:
    modules = sorted(HERE.glob("bench_*.py"))
    if names:
        wanted = {n if n.startswith("bench_") else "bench_" + n for n in names}
        unknown = wanted - {m.stem for m in modules}
        if unknown:
            sys.exit(f"run_all: unknown benchmark(s) {sorted(unknown)}; available: {[m.stem for m in modules]}")
        modules = [m for m in modules if m.stem in wanted]
    return modules


def load(path: pathlib.Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(HERE))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(HERE))
    return module


def format_table(rows: list[dict]) -> str:
    keys = list(rows[0])
    cells = [[_fmt(r.get(k)) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths))  # noqa: E731
    return "\n".join([line(keys), line(["-" * w for w in widths])] + [line(c) for c in cells])


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def print_result(name: str, result: dict) -> None:
    print(f"\n== {name} ==")
    for key, value in result.items():
        if isinstance(value, list) and value and all(isinstance(r, dict) for r in value):
            print(f"-- {key}")
            print(format_table(value))
        else:
            print(f"{key}: {value}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    parser.add_argument("--output", type=pathlib.Path, default=RESULTS / "latest.json")
    args = parser.parse_args(argv)

    modules = discover(args.names)
    report = {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "benchmarks": {},
    }
    failed = []
    if not modules:
        print("run_all: no bench/bench_*.py modules yet")
    for path in modules:
        started = time.perf_counter()
        try:
            result = load(path).run()
            if not isinstance(result, dict):
                raise TypeError(f"{path.name}: run() must return a dict, got {type(result).__name__}")
        except Exception:  # a failing benchmark is reported, the others still run
            traceback.print_exc()
            failed.append(path.stem)
            result = {"error": traceback.format_exc(limit=3)}
        else:
            print_result(path.stem, result)
        result["wall_time_s"] = time.perf_counter() - started
        report["benchmarks"][path.stem] = result

    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(f"\nrun_all: wrote {args.output}")
    if failed:
        print(f"run_all: FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
