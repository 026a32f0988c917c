"""Allow ``python -m lyftprep``."""

import sys

from lyftprep.cli import main

sys.exit(main())
