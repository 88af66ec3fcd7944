"""`python -m dcvsmnet ...` is the `dcvsm` command."""

import sys

from .cli import main

sys.exit(main())
