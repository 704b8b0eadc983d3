import sys

from ductjax.cli import main

sys.exit(main())
