"""``python -m mocap``: the NatNet -> Zenoh bridge (same as ``tello-npe bridge``)."""

import sys

from mocap.bridge import main

if __name__ == "__main__":
    sys.exit(main())
