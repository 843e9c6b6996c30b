"""``posecast evaluate``: measurements of the engine on real motion, one sub-command each.

Each module named in ``EVALUATIONS`` (``posecast.commands.<name>``) exposes
``register(subparsers)`` and adds its own ``posecast evaluate <what>`` sub-command, the
way ``posecast.cli`` registers top-level commands: adding an evaluation is one module
and one line here.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

#: Evaluation sub-command modules, in the order they appear in ``posecast evaluate --help``.
EVALUATIONS: tuple[str, ...] = ("evaluate_idle", "evaluate_naturalize")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "evaluate",
        help="measure the engine on motion capture (held-out protocols)",
        description="Held-out measurements of the engine on motion capture: "
        + ", ".join(f"posecast evaluate {m.removeprefix('evaluate_')}" for m in EVALUATIONS)
        + ".",
    )
    evsub = p.add_subparsers(dest="evaluation", metavar="WHAT")
    for name in EVALUATIONS:
        importlib.import_module(f"posecast.commands.{name}").register(evsub)
    p.set_defaults(func=lambda args: _no_evaluation(p, args))


def _no_evaluation(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    del args
    parser.print_help()
    return 2
