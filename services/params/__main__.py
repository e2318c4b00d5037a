import sys

from services.params.node import main

sys.exit(main())
