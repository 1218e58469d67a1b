"""``python -m gen3jax.cli``: the ``gen3jax`` command, for an environment whose scripts are not on the path."""

import sys

from gen3jax.cli import main

sys.exit(main())
