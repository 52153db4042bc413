"""``scim recover BAG``: turn an interrupted recording (``BAG.partial``, left by a killed recorder) into a complete
bag that ``ros2 bag``, the mcap reader and rosbags open.

Every message up to the recorder's last flush is kept, with each topic's QoS; the bag is written aside and renamed
into place at the end, and the partial folder is removed afterwards (``--keep-partial`` keeps it).
"""

from __future__ import annotations

import argparse
import sys

from scim_ros.errors import BagError


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="scim recover", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", help="the interrupted recording: BAG.partial, or BAG (its .partial is found)")
    ap.add_argument("-o", "--out", default=None, help="bag to write (default: the bag the recording was to become)")
    ap.add_argument("--keep-partial", action="store_true", help="keep the partial folder after recovering")
    ap.add_argument("--force", action="store_true", help="replace an existing bag at the output")
    args = ap.parse_args(argv)

    from scim_ros.data.bag import recover

    try:
        rep = recover(args.bag, args.out, keep_partial=args.keep_partial, force=args.force)
    except (BagError, OSError) as exc:
        print(f"scim recover: {exc}", file=sys.stderr)
        return 1
    print(f"{rep.path}: {rep.messages} messages recovered from {rep.source}")
    for topic, n in rep.topics.items():
        print(f"  {topic}: {n}")
    return 0
