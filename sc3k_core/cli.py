"""Command-line entry points: sc3k-train, sc3k-eval (its steps: eval_cli.py; sc3k-bench
lives in sc3k_ros/bench.py).

User mistakes (bad config, missing data, bad checkpoint) end with one clear error line and a
non-zero exit, never a traceback.
"""
from __future__ import annotations

import argparse
import shlex
import sys

from .checkpoint import CheckpointError
from .config import ConfigError
from .data import DataError
from .device import DeviceError
from .preprocess import InputError

USER_ERRORS = (CheckpointError, ConfigError, DataError, DeviceError, InputError)


def run_cli(name: str, fn, argv=None) -> int:
    """Call fn(argv); map the package's error types to one line on stderr and exit code 2."""
    from .trainer import TrainingError
    try:
        return int(fn(argv) or 0)
    except USER_ERRORS + (TrainingError,) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


def _train(argv) -> int:
    from .config import load_config
    from .trainer import train
    ap = argparse.ArgumentParser(prog="sc3k-train", description="Self-supervised SC3K training. "
                                 "Overrides: section.key=value (e.g. train.epochs=50).")
    ap.add_argument("--config", help="YAML config file")
    ap.add_argument("--resume", action="store_true", help="continue from OUT_DIR/last.safetensors")
    ap.add_argument("--quiet", action="store_true", help="no progress bar / epoch lines")
    ap.add_argument("overrides", nargs="*", help="section.key=value")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    command = " ".join(["sc3k-train"] + [shlex.quote(a) for a in (argv if argv is not None
                                                                    else sys.argv[1:])])
    best = train(cfg, resume=args.resume, show_progress=not args.quiet, command=command)
    print(f"best checkpoint: {best}")
    return 0


def train_main(argv=None) -> int:
    return run_cli("sc3k-train", _train, argv)


def eval_main(argv=None) -> int:
    from .eval_cli import run_eval
    return run_cli("sc3k-eval", run_eval, argv)


if __name__ == "__main__":
    sys.exit(train_main())
