import sys

from services.learner.node import main

sys.exit(main())
