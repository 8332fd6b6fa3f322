"""`python -m kneecast ...` is the `kneecast` command."""

import sys

from kneecast.cli import main

sys.exit(main())
