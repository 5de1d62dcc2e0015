"""``python -m mavroute`` runs the console script."""

import sys

from mavroute.cli import main

sys.exit(main())
