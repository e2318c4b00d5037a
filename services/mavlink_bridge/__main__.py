import sys

from services.mavlink_bridge.node import main

sys.exit(main())
