"""``python -m hdd_hil ARGS...`` is ``hdd-hil ARGS...``."""
import sys

from .cli import main

sys.exit(main())
