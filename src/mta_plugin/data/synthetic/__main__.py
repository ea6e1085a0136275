"""``python -m mta_plugin.data.synthetic ROOT [options]``."""

import sys

from mta_plugin.data.synthetic.cli import main

sys.exit(main())
