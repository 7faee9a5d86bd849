import sys

from tello_npe.cli import main

sys.exit(main())
