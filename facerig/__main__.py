import sys

from facerig.cli import main

sys.exit(main())
