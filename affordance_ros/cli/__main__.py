"""``python -m affordance_ros.cli``: the affordance command."""

import sys

from . import main

sys.exit(main())
