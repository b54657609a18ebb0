"""Reads a dexbridge MCAP session log with the `mcap` package and prints
what the Rust test checks: message counts and schema names per topic, the
first frame's seq and the child frames of the first /tf message."""

import json
import sys

from mcap.reader import make_reader


def main(path: str) -> None:
    counts, schemas = {}, {}
    first_frame_seq = tf_children = None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "no summary section"
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            assert schema.encoding == "jsonschema", schema.encoding
            json.loads(schema.data)
            assert channel.message_encoding == "json"
            data = json.loads(message.data)
            if channel.topic == "/tracking/frames" and first_frame_seq is None:
                first_frame_seq = data["seq"]
                assert len(data["headMatrix"]) == 16
            if channel.topic == "/tf" and tf_children is None:
                tf_children = [t["child_frame_id"] for t in data["transforms"]]
    json.dump({"counts": counts, "schemas": schemas, "first_frame_seq": first_frame_seq,
               "tf_children": tf_children}, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
