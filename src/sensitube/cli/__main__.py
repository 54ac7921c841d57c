"""``python -m sensitube.cli VERB ...``: the same as the ``sensitube`` command."""

import sys

from . import main

sys.exit(main())
