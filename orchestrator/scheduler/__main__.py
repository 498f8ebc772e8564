"""`python -m orchestrator.scheduler EXP`: what a detached scheduler runs."""

import sys

from orchestrator.scheduler.daemon import main

sys.exit(main())
