import sys

from plas.cli import main

sys.exit(main())
