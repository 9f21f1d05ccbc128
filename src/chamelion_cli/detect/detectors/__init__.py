"""Change detectors behind one protocol (see :mod:`chamelion_cli.detect.detectors.base`).

Kept import-light: the CLI reads :data:`DEFAULT_METHOD` from here while building ``--help``.
"""

# The method `chamelion detect` runs when none is named: the learned detector
# (detectors/learned.py) with the shipped weights in chamelion_cli/model/weights/.
DEFAULT_METHOD = "chamelion"
