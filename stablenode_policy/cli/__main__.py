"""``python -m stablenode_policy.cli``: the ``stablenode`` command."""

import sys

from stablenode_policy.cli import main

if __name__ == "__main__":
    sys.exit(main())
