import sys

from services.foxglove_bridge.node import main

sys.exit(main())
