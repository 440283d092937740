"""Test-wide settings: no attached OAK-D here, so depthai's USB warning is noise."""

import os

os.environ.setdefault("DEPTHAI_LEVEL", "error")
