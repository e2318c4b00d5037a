import sys

from services.recorder.node import main

sys.exit(main())
