import sys

from dstr.cli import main

sys.exit(main())
