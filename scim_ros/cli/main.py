"""``scim``: the command line. Each sub-command lives in ``scim_ros.cli.<name>``.

Sub-commands are imported lazily so that ``scim synth`` does not pay for torch or rclpy.
"""

from __future__ import annotations

import importlib
import sys

from scim_ros.allocator import keep_freed_memory

COMMANDS: dict[str, str] = {
    "synth": "generate synthetic ScanNet-format scenes with ground truth",
    "convert": "convert a ScanNet scene folder or .sens file to a rosbag2",
    "recover": "turn an interrupted recording (BAG.partial) into a complete bag",
    "launch": "start the node graph from a YAML config (one process per node)",
    "pretrain": "train the base segmentation model on synthetic scenes",
    "discover": "cluster a finished trajectory and compile pseudo-labels (offline, on a bag)",
    "train": "fine-tune the model on recorded pseudo-labels (class-incremental)",
    "evaluate": "evaluate predictions against ground truth (paper's protocol)",
    "benchmark": "run the whole comparison on several synthetic scenes and write a report",
    "demo": "the main job: synth -> bag -> ROS graph -> pseudo-labels -> train -> evaluate",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: scim COMMAND [options]\n\ncommands:")
        for name, text in COMMANDS.items():
            print(f"  {name:<10} {text}")
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        print(f"scim: unknown command {name!r} (see 'scim --help')", file=sys.stderr)
        return 2
    keep_freed_memory()
    module = importlib.import_module(f"scim_ros.cli.{name}")
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
