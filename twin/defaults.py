"""The twin's defaults that ``servonet twin fit --help`` shows.

They live apart from :mod:`twin.diagnose` so the CLI can declare its options without importing
numpy, scipy and numba (see :mod:`cli.twin`).
"""

from __future__ import annotations

#: Most effects the residual diagnosis adds to the rigid baseline, one per step.
MAX_STEPS = 8
