import sys

from epvajax.cli import main

sys.exit(main())
