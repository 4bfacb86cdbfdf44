import sys

from align_ctrl.cli import main

sys.exit(main())
