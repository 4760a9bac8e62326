"""The tactile sensor's command: `python -m tools.tactile_images --bench | --calibrate | --gallery out.png`.

tactile.main holds the work; it takes the robot rig from its caller, here sim_env.panda_rig, so that the
library module tactile.py never imports sim_env (which imports it).
"""
from __future__ import annotations

import sys

import sim_env
import tactile

if __name__ == "__main__":
    sys.exit(tactile.main(sys.argv[1:], sim_env.panda_rig))
