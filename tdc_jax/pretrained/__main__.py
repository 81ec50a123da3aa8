import sys

from tdc_jax.pretrained.export import main

sys.exit(main())
