"""Run ``experiments.sweep`` on the test double ``fake_trainer`` (a worker process for tests).

python tests/sweep_worker.py --space FILE --study NAME ... (the sweep's own options)
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import fake_trainer  # noqa: E402

from experiments import sweep  # noqa: E402

if __name__ == "__main__":
    sys.exit(sweep.main(sys.argv[1:], backend=fake_trainer))
