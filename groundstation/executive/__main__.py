import sys

from groundstation.executive.node import main

sys.exit(main())
