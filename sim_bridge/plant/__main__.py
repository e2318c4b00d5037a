import sys

from sim_bridge.plant.node import main

sys.exit(main())
