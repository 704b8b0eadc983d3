import sys

from ductjax.commands import main

sys.exit(main())
