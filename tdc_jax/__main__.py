import sys

from tdc_jax.cli import main

sys.exit(main())
