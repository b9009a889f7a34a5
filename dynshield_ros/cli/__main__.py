"""`python -m dynshield_ros.cli ...` is `dynshield ...`."""
import sys

from . import main

sys.exit(main())
