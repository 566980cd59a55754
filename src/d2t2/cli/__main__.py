import sys

from d2t2.cli import main

sys.exit(main())
