"""``python -m drivecast``: the same as the ``drivecast`` command."""

import sys

from drivecast.cli import main

sys.exit(main())
