"""``python -m servoflow.daemon.cli``: the ``servoflow`` command."""
from .main import main

raise SystemExit(main())
