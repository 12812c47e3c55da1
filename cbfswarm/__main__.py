"""``python -m cbfswarm``: the ``cbfswarm`` command line."""

import sys

from cbfswarm.cli import main

sys.exit(main())
