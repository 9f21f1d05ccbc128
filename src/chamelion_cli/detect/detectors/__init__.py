"""Change detectors behind one protocol (see :mod:`chamelion_cli.detect.detectors.base`).

Kept import-light: the CLI reads :data:`DEFAULT_METHOD` from here while building ``--help``.
"""

# The method `chamelion detect` runs when none is named. Issue #7 flips this to "chamelion" when the
# learned detector (detectors/learned.py) lands.
DEFAULT_METHOD = "visibility"
