"""``python -m eyesurg``: the ``eyesurg`` command."""

import sys

from eyesurg.cli import main

sys.exit(main())
