import sys

from dare_jax.cli import main

sys.exit(main())
