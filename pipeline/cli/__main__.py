"""``python -m pipeline.cli``: the same as the ``dfd`` command."""

import sys

from pipeline.cli.app import main

sys.exit(main())
