"""``python -m featloc.cli``: the ``featloc`` command without its console script."""

import sys

from featloc.cli.main import main

sys.exit(main())
