#!/usr/bin/env python3
"""Forward Apple Vision Pro hand tracking to the bridge over zenoh.

Each headset update becomes one Vision Pro JSON frame object (the format of
bridge/src/tracking/json.rs and bridge/TRACKING.md):

    {"timestamp": s, "seq": n, "headMatrix": [16],
     "leftHand": {"wrist": [16], "thumbKnuckle": [16], ...} | null,
     "rightHand": ...}

matrices column-major, native Y-up world, joints wrist-local except
`wrist`, published on the key `dexbridge/tracking/frames` (the bridge's
`--source zenoh`), at the rate the headset sends.

    avp_forward.py --avp-ip 10.0.0.12 [--connect tcp/HOST:7447]
    avp_forward.py --from-jsonl session.jsonl [--rate 90]

Without --zenoh-config the session is a zenoh peer that connects to
--connect (default tcp/127.0.0.1:7447, where the bridge listens), listens
nowhere and has multicast scouting off. --zenoh-config FILE loads a zenoh
JSON5 config instead (TLS, mTLS, other endpoints); --connect is then added
to its connect endpoints only when given.

The headset path needs the `avp_stream` package (imported only there); the
--from-jsonl path replays a recording (at recorded timing, or at --rate HZ)
and needs only `eclipse-zenoh`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

DEFAULT_KEY = "dexbridge/tracking/frames"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"

# bridge/src/tracking/frame.rs JOINT_NAMES (ARKit HandSkeleton.JointName order,
# which is also the order of avp_stream's 25 finger matrices).
JOINT_NAMES = [
    "wrist",
    "thumbKnuckle",
    "thumbIntermediateBase",
    "thumbIntermediateTip",
    "thumbTip",
    "indexFingerMetacarpal",
    "indexFingerKnuckle",
    "indexFingerIntermediateBase",
    "indexFingerIntermediateTip",
    "indexFingerTip",
    "middleFingerMetacarpal",
    "middleFingerKnuckle",
    "middleFingerIntermediateBase",
    "middleFingerIntermediateTip",
    "middleFingerTip",
    "ringFingerMetacarpal",
    "ringFingerKnuckle",
    "ringFingerIntermediateBase",
    "ringFingerIntermediateTip",
    "ringFingerTip",
    "littleFingerMetacarpal",
    "littleFingerKnuckle",
    "littleFingerIntermediateBase",
    "littleFingerIntermediateTip",
    "littleFingerTip",
]
FOREARM_JOINT_NAMES = ["forearmWrist", "forearmArm"]


def fail(message: str) -> None:
    """Exit with a one-line error."""
    print(f"avp_forward: {message}", file=sys.stderr)
    sys.exit(2)


def col_major(m) -> list:
    """A 4x4 (numpy or nested list, row-major indexing) as 16 column-major floats."""
    return [float(m[r][c]) for c in range(4) for r in range(4)]


def hand_object(wrist, fingers) -> dict:
    """The joint-name object of one hand: world `wrist`, wrist-local fingers
    (25 matrices, or 27 with the forearm pair; the first is the wrist itself
    and is replaced by the world pose)."""
    out = {"wrist": col_major(wrist)}
    for i, name in enumerate(JOINT_NAMES[1:], start=1):
        out[name] = col_major(fingers[i])
    if len(fingers) >= 27:
        for i, name in enumerate(FOREARM_JOINT_NAMES, start=25):
            out[name] = col_major(fingers[i])
    return out


def frame_object(timestamp: float, seq: int, head, left, right) -> dict:
    """The Vision Pro JSON frame object; `left`/`right` are (wrist, fingers) or None."""
    return {
        "timestamp": timestamp,
        "seq": seq,
        "headMatrix": col_major(head),
        "leftHand": hand_object(*left) if left is not None else None,
        "rightHand": hand_object(*right) if right is not None else None,
    }


def open_publisher(args):
    """A zenoh session and a publisher on args.key."""
    try:
        import zenoh
    except ImportError:
        fail("the eclipse-zenoh package is missing (pip install eclipse-zenoh)")
    try:
        if args.zenoh_config:
            conf = zenoh.Config.from_file(args.zenoh_config)
            if args.connect:
                conf.insert_json5("connect/endpoints", json.dumps(args.connect))
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("connect/endpoints", json.dumps(args.connect or [DEFAULT_CONNECT]))
            conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        publisher = session.declare_publisher(args.key)
    except Exception as e:  # zenoh raises its own ZError
        fail(f"zenoh: {e}")
    return session, publisher


def wait_for_subscriber(publisher, timeout_s: float) -> bool:
    """Waits until a subscriber matches the publisher (so the first frames are
    not lost), at most timeout_s; True when one did."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if publisher.matching_status.matching:
                return True
        except AttributeError:  # a zenoh without the matching API
            time.sleep(min(1.0, timeout_s))
            return False
        time.sleep(0.01)
    return False


def replay_jsonl(args, publisher) -> int:
    """Publishes each good line of a recording, unchanged; returns the count."""
    try:
        f = open(args.from_jsonl, "rb")
    except OSError as e:
        fail(f"{args.from_jsonl}: {e.strerror}")
    sent = skipped = 0
    first_ts = start = None
    period = 1.0 / args.rate if args.rate else None
    with f:
        for lineno, raw in enumerate(f, start=1):
            text = raw.strip()
            if not text:
                continue
            try:
                ts = float(json.loads(text)["timestamp"])
            except (ValueError, KeyError, TypeError):
                skipped += 1
                print(f"avp_forward: {args.from_jsonl}: line {lineno}: not a frame object, skipped",
                      file=sys.stderr)
                continue
            now = time.monotonic()
            if start is None:
                start, first_ts = now, ts
            due = start + (sent * period if period else ts - first_ts)
            if due > now:
                time.sleep(due - now)
            publisher.put(bytes(text))
            sent += 1
    if skipped:
        print(f"avp_forward: skipped {skipped} malformed lines", file=sys.stderr)
    return sent


def undo_avp_axes(streamer, latest):
    """Head and wrists of avp_stream's `latest` back in the headset's native
    Y-up world. avp_stream left-multiplies wrists and head by its
    `axis_transform` (Y-up to Z-up) and right-multiplies the head by a -90
    degree x rotation; both are undone here. Fingers are wrist-local and
    untouched."""
    import numpy as np

    axis = getattr(streamer, "axis_transform", None)
    if axis is None:
        axis = [[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]
    axis = np.asarray(axis, dtype=np.float64).reshape(4, 4)
    inv = np.linalg.inv(axis)
    c, s = np.cos(np.radians(-90)), np.sin(np.radians(-90))
    rx = np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])
    head = inv @ np.asarray(latest["head"]).reshape(4, 4) @ np.linalg.inv(rx)
    wrist = {side: inv @ np.asarray(latest[f"{side}_wrist"]).reshape(4, 4)
             for side in ("left", "right")}
    return head, wrist


def forward_headset(args, publisher) -> int:
    """Publishes each new headset update until interrupted; returns the count."""
    try:
        from avp_stream import VisionProStreamer
    except ImportError:
        fail("the avp_stream package is missing (pip install avp_stream), "
             "or use --from-jsonl")
    import numpy as np

    streamer = VisionProStreamer(ip=args.avp_ip, record=False)
    last = None
    sent = 0
    while True:
        latest = streamer.latest
        if latest is None or latest is last:
            time.sleep(0.0005)
            continue
        last = latest
        ts = time.monotonic()
        if args.keep_avp_axes:
            head = np.asarray(latest["head"]).reshape(4, 4)
            wrist = {s: np.asarray(latest[f"{s}_wrist"]).reshape(4, 4) for s in ("left", "right")}
        else:
            head, wrist = undo_avp_axes(streamer, latest)
        hands = {}
        for side in ("left", "right"):
            fingers = np.asarray(latest[f"{side}_fingers"])
            hands[side] = (wrist[side], fingers) if len(fingers) >= 25 else None
        sent += 1
        frame = frame_object(ts, sent, head, hands["left"], hands["right"])
        publisher.put(json.dumps(frame, separators=(",", ":")).encode())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--avp-ip", help="the Vision Pro's address (avp_stream)")
    src.add_argument("--from-jsonl", metavar="FILE", help="replay a JSONL recording instead")
    p.add_argument("--rate", type=float, metavar="HZ",
                   help="with --from-jsonl: publish at HZ instead of recorded timing")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint to connect to (default {DEFAULT_CONNECT}); repeatable")
    p.add_argument("--key", default=DEFAULT_KEY, help=f"key expression (default {DEFAULT_KEY})")
    p.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--wait-subscriber", type=float, default=10.0, metavar="S",
                   help="with --from-jsonl: wait up to S seconds for the bridge to subscribe")
    p.add_argument("--keep-avp-axes", action="store_true",
                   help="publish avp_stream's Z-up poses as they are (not the native Y-up)")
    args = p.parse_args(argv)
    if args.rate is not None and args.rate <= 0:
        fail("--rate must be positive")
    session, publisher = open_publisher(args)
    try:
        if args.from_jsonl:
            if not wait_for_subscriber(publisher, args.wait_subscriber):
                print("avp_forward: no subscriber yet; publishing anyway", file=sys.stderr)
            n = replay_jsonl(args, publisher)
            print(f"avp_forward: published {n} frames on {args.key}", file=sys.stderr)
        else:
            forward_headset(args, publisher)
    except KeyboardInterrupt:
        pass
    finally:
        # Give the last samples time to leave before closing.
        time.sleep(0.2)
        publisher.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
