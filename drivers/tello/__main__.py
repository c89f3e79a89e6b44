import sys

from drivers.tello.node import main

sys.exit(main())
