"""`python -m sc3k_core.training ...` = sc3k-train (torchrun's entry)."""
import sys

from sc3k_core.training.cli import main


sys.exit(main())
