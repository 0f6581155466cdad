"""`python -m deploy.cli`: the qfleet command (what the cluster manifests run)."""

import sys

from deploy.cli.main import main

sys.exit(main())
