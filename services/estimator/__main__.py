import sys

from services.estimator.node import main

sys.exit(main())
