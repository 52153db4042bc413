"""The rclpy nodes, one module each: convert messages, call the core, publish (console scripts ``<name>_node``)."""

import pkgutil
import sys
from pathlib import Path

from scim_ros.ros import runtime

# Started as a node process (``python -m scim_ros.ros.nodes.<name>_node``, while runpy still locates the module,
# or the ``<name>_node`` console script): a stop is handled from here on, while the node module goes on to
# import rclpy and torch (seconds), instead of a KeyboardInterrupt traceback from somewhere inside that import.
if sys.argv[:1] == ["-m"] or Path(sys.argv[0] if sys.argv else "").name in {
        m.name for m in pkgutil.iter_modules(__path__)}:
    runtime.STOP.install("import")
