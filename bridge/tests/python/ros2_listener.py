"""Listens like a Raspberry Pi running zenoh-bridge-ros2dds would: a zenoh
peer listening on ENDPOINT subscribes to NAMESPACE/**, decodes each
sensor_msgs/msg/JointState and std_msgs/msg/Header (heartbeat) with the
`rosbags` CDR deserializer, and after SECONDS prints one JSON summary: per
key the count, the rate, the joint names and every position vector.

usage: ros2_listener.py ENDPOINT NAMESPACE SECONDS
"""
import json
import sys
import time

import zenoh
from rosbags.typesys import Stores, get_typestore


def main():
    endpoint, namespace, seconds = sys.argv[1], sys.argv[2].strip("/"), float(sys.argv[3])
    store = get_typestore(Stores.ROS2_HUMBLE)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    out = {}
    with zenoh.open(conf) as session:

        def on_sample(sample):
            key = str(sample.key_expr)
            data = bytes(sample.payload.to_bytes())
            entry = out.setdefault(key, {"count": 0, "first": time.monotonic()})
            entry["count"] += 1
            entry["last"] = time.monotonic()
            if key.endswith("/heartbeat"):
                msg = store.deserialize_cdr(data, "std_msgs/msg/Header")
                entry["frame_id"] = msg.frame_id
            else:
                msg = store.deserialize_cdr(data, "sensor_msgs/msg/JointState")
                entry["names"] = list(msg.name)
                entry.setdefault("positions", []).append([float(x) for x in msg.position])
                entry["stamp"] = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9

        sub = session.declare_subscriber(f"{namespace}/**", on_sample)
        print(json.dumps({"listening": endpoint}), flush=True)
        time.sleep(seconds)
        sub.undeclare()
    for e in out.values():
        span = e.pop("last") - e.pop("first")
        e["rate_hz"] = (e["count"] - 1) / span if span > 0 else 0.0
    print(json.dumps(out))


if __name__ == "__main__":
    main()
