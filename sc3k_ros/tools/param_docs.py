"""The parameter reference (docs/PARAMETERS.md) and the shipped params file
(config/keypoint_node.yaml), generated from the one parameter table
(sc3k_ros.node.params.PARAMETERS): `python -m sc3k_ros.tools.param_docs` writes both,
`--check` fails when either differs from the table (the test suite runs it)."""
from __future__ import annotations

import argparse
from pathlib import Path
import sys
import textwrap

import yaml

from sc3k_core.inference.settings import LIMITS
from sc3k_ros.node.params import PARAMETERS

ROOT = Path(__file__).resolve().parents[2]
DOC = Path("docs") / "PARAMETERS.md"
YAML = Path("config") / "keypoint_node.yaml"


def _range(name: str, p) -> str:
    """A parameter's accepted values in words: its descriptor range (an estimator setting's
    own limit, where 0 has a meaning of its own), or its values text."""
    if name in LIMITS and LIMITS[name].zero:
        return f"0, {LIMITS[name].lo}-{LIMITS[name].hi}"
    for key in ("integer_range", "floating_point_range"):
        for r in p.extra.get(key, []):
            return f"{r.from_value:g}-{r.to_value:g}"
    if p.values:
        return p.values
    return "true, false" if isinstance(p.default, bool) else ""


def _shown(value) -> str:
    """A default as the docs and the params file write it (YAML flow style)."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def render_markdown() -> str:
    lines = ["# keypoint_node parameters", "",
             "Generated from the parameter table (`sc3k_ros/node/params.py`) by "
             "`python -m sc3k_ros.tools.param_docs`; the test suite fails when this file and "
             "the table disagree. Read-only parameters are set at start-up only (`--ros-args "
             "-p name:=value` or a params file); the others also with `ros2 param set` (a "
             "refused value is answered with the reason, an accepted one is logged).", "",
             "| name | default | values | read-only | meaning |", "|---|---|---|---|---|"]
    for name, p in PARAMETERS.items():
        values = _range(name, p).replace("|", "\\|")
        lines.append(f"| `{name}` | `{_shown(p.default)}` | {values} | "
                     f"{'yes' if p.read_only else 'no'} | {p.description} |")
    return "\n".join(lines) + "\n"


def render_yaml() -> str:
    lines = ["# keypoint_node's parameters, each at its default (generated from the parameter",
             "# table by `python -m sc3k_ros.tools.param_docs`; the reference:",
             "# docs/PARAMETERS.md).",
             "# Keyed '/**' so every instance picks them up whatever its name or namespace:",
             "#   ros2 run sc3k_ros keypoint_node --ros-args --params-file keypoint_node.yaml",
             "/**:", "  ros__parameters:"]
    for name, p in PARAMETERS.items():
        values = _range(name, p)
        text = p.description + (f" ({values})" if values else "")
        lines += textwrap.wrap(text, 95, initial_indent="    # ", subsequent_indent="    # ")
        lines.append(f"    {name}: {_shown(p.default)}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sc3k_ros.tools.param_docs",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(ROOT), help="the package's source folder")
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 when a file "
                    "differs from the table")
    args = ap.parse_args(argv)
    root = Path(args.root)
    stale = []
    for rel, text in ((DOC, render_markdown()), (YAML, render_yaml())):
        path = root / rel
        if not path.is_file() or path.read_text() != text:
            stale.append(str(rel))
            if not args.check:
                path.write_text(text)
    if stale:
        print(f"{'out of date' if args.check else 'written'}: {', '.join(stale)}",
              file=sys.stderr)
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
