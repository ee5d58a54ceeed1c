"""Train the deep-RL drift baseline (PPO) on a drift task.

The code is in mjdrift/cli/train_rl.py (``python -m mjdrift.cli.train_rl`` is the same).
"""

import sys

from mjdrift.cli.train_rl import main

if __name__ == "__main__":
    sys.exit(main())
