"""``python -m taskqp ...``: the ``taskqp`` command line."""

import sys

from taskqp.cli.main import main

sys.exit(main())
