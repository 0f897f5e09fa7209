"""MAE on a new fingertip against the number of calibration frames: ``tactile-experiments newsensor``'s code
(training/experiments/newsensor.py), kept under this name for the commands in results/calibration/README.md."""

import sys

from training.experiments.newsensor import main

if __name__ == "__main__":
    sys.exit(main())
