"""The ``taskqp design`` command.

``taskqp design``: checked before the optimisation (one-line error, exit code
2): ``--max-nfev`` ≥ 1, the tolerances finite and > 0, ``--name`` (and the
optimised table's name, which names its file) a plain file name — no folder
part, no ``..`` — so nothing is written outside ``--out``; ``--out`` a folder
that can be written. A non-empty ``--out`` that holds no previous ``taskqp
design`` output (``.taskqp-design.json``, or a design.json that lists its
files) is refused unless ``--force``; the previous design outputs there are
removed just before the new ones are written, other files are kept. With
``--json`` stdout carries the JSON object alone.

The checks and the process boundary are :mod:`taskqp.boundary`'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

from taskqp.boundary import OutputDir, StdoutToStderr, check_file_name, check_number, guarded
from taskqp.design.parameters import Weights, load_table
from taskqp.design.plot import plot_design
from taskqp.design.report import write_dh_table
from taskqp.design.solve import optimize_structure
from taskqp.jsonable import jsonable
from taskqp.model import dh

__all__ = ["design_main"]

_DEFAULT_FREE = "default: every non-zero a and d of the table plus base.x, base.y, base.z"


def _default_free(table: dh.DHTable) -> list[str]:
    names = [f"{j.name}.{f}" for j in table.joints for f in ("a", "d") if getattr(j, f) != 0.0]
    return [*names, "base.x", "base.y", "base.z"]


def design_main(argv: Sequence[str] | None = None) -> int:
    """``taskqp design PATTERN [--robot R] [--free SPEC ...] [--weights K=V,...] --out DIR``.

    Prints the before/after table (or one JSON object with ``--json``),
    writes ``DIR/<robot>_opt.toml`` (robots/ format), ``DIR/design.json`` and
    ``DIR/design.png``. Exit code 0 when every hole is reached after the
    optimisation, 1 when some are not, 2 on an input error.
    """
    parser = argparse.ArgumentParser(
        prog="taskqp design",
        description="optimise a DH robot's structure (link lengths, offsets, base pose) so it "
        "reaches every hole of a drilling pattern within its joint limits",
    )
    parser.add_argument("pattern", help="a drilling pattern file (TOML) or a shipped name "
                        "(robots/patterns/*.toml, e.g. tunnel_5x5_far)")
    parser.add_argument("--robot", default="drill_boom",
                        help="DH table robot: a robots/ name, planar:N or a .toml path")
    parser.add_argument("--free", action="append", default=None, metavar="SPEC",
                        help="free parameter(s), comma-separated, repeatable: NAME, NAME=LO:HI "
                        "or NAME=+-D (m; angles in degrees); NAME may be a pattern like '*.a'. "
                        + _DEFAULT_FREE)
    parser.add_argument("--weights", action="append", default=[], metavar="K=V,...",
                        help="objective weights: position, orientation, joint_margin, "
                        "link_length, manipulability, structure_change "
                        f"(defaults {dataclasses.asdict(Weights())})")
    parser.add_argument("--orientation", choices=("direction", "full", "position"), default=None,
                        help="override the pattern's orientation requirement")
    parser.add_argument("--position-tolerance", type=float, default=1e-3,
                        help="a hole is reached within this position error (m)")
    parser.add_argument("--angle-tolerance", type=float, default=1e-3,
                        help="... and this orientation error (rad)")
    parser.add_argument("--max-nfev", type=int, default=500,
                        help="evaluation budget of the joint optimisation")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="write the optimised table, design.json and design.png here")
    parser.add_argument("--name", default=None,
                        help="name of the optimised robot (and of its file NAME.toml in --out)")
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty --out that holds no previous design output")
    parser.add_argument("--no-plot", action="store_true", help="do not write design.png")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(None if argv is None else list(argv))
    return guarded(lambda: _design(args))


#: The fixed names ``taskqp design`` writes in ``--out`` (and NAME.toml).
OUTPUTS = ("design.json", "design.png")


def previous_outputs(folder: Path) -> list[str] | None:
    """The files of a ``taskqp design`` output in ``folder`` written before manifests
    (its design.json lists them), or None."""
    try:
        data = json.loads((folder / "design.json").read_text())
    except (OSError, ValueError):
        return None
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, dict) or "before" not in data:
        return None
    names = [Path(str(f)).name for f in files.values()]
    return [n for n in dict.fromkeys([*OUTPUTS, *names]) if n.endswith((".json", ".png", ".toml"))]


def _design(args: argparse.Namespace) -> int:
    check_number("--max-nfev", args.max_nfev, low=1)
    check_number("--position-tolerance", args.position_tolerance, low=0.0, strict_low=True)
    check_number("--angle-tolerance", args.angle_tolerance, low=0.0, strict_low=True)
    if args.name is not None:
        check_file_name("--name", args.name)
    table = load_table(args.robot)
    name = args.name or f"{table.name}_opt"  # optimize_structure's default
    if args.out is not None:
        check_file_name("--name" if args.name else "the optimised table's name (--name)", name)
    out = None if args.out is None else OutputDir(args.out, "design", force=args.force,
                                                  recognise=previous_outputs, forced=OUTPUTS)
    with StdoutToStderr(args.json):
        weights = Weights.parse(args.weights) if args.weights else Weights()
        free = args.free if args.free else _default_free(table)
        result = optimize_structure(
            table, args.pattern, free, weights,
            orientation=args.orientation,
            position_tolerance=args.position_tolerance,
            angle_tolerance=args.angle_tolerance,
            max_nfev=args.max_nfev,
            name=name,
        )
        if out is not None:
            header = (
                f"Generated by `taskqp design` from {table.name!r} for pattern "
                f"{result.pattern.name!r} ({len(result.pattern)} holes).\n"
                f"Free parameters: {', '.join(f.name for f in result.free)}.\n"
                f"Holes reached: {result.before.n_reached} before, "
                f"{result.after.n_reached} after.\n"
                "Format: see the header of robots/drill_boom.toml."
            )
            file_name = check_file_name("--name", f"{result.table_after.name}.toml")
            out.clear()
            toml_path = write_dh_table(result.table_after, out.path / file_name, header)
            result.files["table"] = str(toml_path)
            if not args.no_plot:
                result.files["plot"] = str(plot_design(result, out.path / "design.png"))
            result.files["json"] = str(out.path / "design.json")
            (out.path / "design.json").write_text(json.dumps(jsonable(result.to_dict()),
                                                             indent=2))
            out.commit(result.files.values())
    if args.json:
        print(json.dumps(jsonable(result.to_dict())), flush=True)
    else:
        print(result.summary())
    return 0 if result.all_reached else 1
