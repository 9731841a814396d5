"""``python -m featloc.cli``: the ``featloc`` command without its console script."""

import sys

from featloc.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
