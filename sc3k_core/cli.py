"""The commands' common shape: user mistakes (bad config, missing data, bad checkpoint) end
with one clear error line and a non-zero exit, never a traceback. The commands themselves:
sc3k-train (training/cli.py), sc3k-eval (evaluation/cli.py); sc3k-bench and sc3k-demo live in
sc3k_ros/tools.
"""
from __future__ import annotations

import sys

from sc3k_core.checkpoint import CheckpointError
from sc3k_core.config import ConfigError
from sc3k_core.data.readers import DataError
from sc3k_core.device import DeviceError
from sc3k_core.preprocess import InputError


USER_ERRORS = (CheckpointError, ConfigError, DataError, DeviceError, InputError)


def run_cli(name: str, fn, argv=None, errors: tuple = ()) -> int:
    """Call fn(argv); map the package's error types (and `errors`, a command's own) to one
    line on stderr and exit code 2."""
    try:
        return int(fn(argv) or 0)
    except USER_ERRORS + tuple(errors) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
