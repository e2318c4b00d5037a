import sys

from services.abort_monitor.node import main

sys.exit(main())
