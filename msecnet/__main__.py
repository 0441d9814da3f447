"""`python -m msecnet ...`, the same as the `msecnet` command."""
import sys

from .cli import main

sys.exit(main())
