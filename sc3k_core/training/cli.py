"""sc3k-train: self-supervised training from the command line (`python -m sc3k_core.training`
runs it too, e.g. under torchrun)."""
from __future__ import annotations

import argparse
import shlex
import sys

from sc3k_core.cli import run_cli


def _train(argv) -> int:
    from sc3k_core.config import load_config
    from sc3k_core.training.trainer import train
    ap = argparse.ArgumentParser(prog="sc3k-train", description="Self-supervised SC3K training. "
                                 "Overrides: section.key=value (e.g. train.epochs=50).")
    ap.add_argument("--config", help="YAML config file")
    ap.add_argument("--resume", action="store_true", help="continue from OUT_DIR/last.safetensors")
    ap.add_argument("--quiet", action="store_true", help="no progress bar / epoch lines")
    ap.add_argument("overrides", nargs="*", help="section.key=value")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    given = argv if argv is not None else sys.argv[1:]
    command = " ".join(["sc3k-train"] + [shlex.quote(a) for a in given])
    best = train(cfg, resume=args.resume, show_progress=not args.quiet, command=command)
    print(f"best checkpoint: {best}")
    return 0


def main(argv=None) -> int:
    from sc3k_core.training.trainer import TrainingError
    return run_cli("sc3k-train", _train, argv, (TrainingError,))
