import sys

from msmar_jax.cli import main

sys.exit(main())
