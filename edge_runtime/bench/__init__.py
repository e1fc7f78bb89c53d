"""`usv-edge bench`: timing of the runtime's parts, printed as tables or JSON (`bench model` here;
`bench pipeline` sits beside it). Nothing heavy is imported until a bench runs."""

from __future__ import annotations

import argparse

from edge_runtime.bench import model as model_bench
from edge_runtime.bench import pipeline as pipeline_bench


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser(
        "bench",
        help="time the runtime's parts (model: preprocessing, inference, post-processing)",
        description="Benchmarks of the runtime on this machine. Timings on a shared machine are noisy: "
        "compare numbers from one run only (each bench runs its candidates side by side).",
        epilog="Run `usv-edge bench SUBCOMMAND --help` for the options.",
    )
    commands = bench.add_subparsers(dest="bench_command", metavar="SUBCOMMAND", required=True)
    model_bench.register(commands)
    pipeline_bench.register(commands)
