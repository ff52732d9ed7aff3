import sys

from facerig.cli.main import main

sys.exit(main())
