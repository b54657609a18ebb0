"""Reads a dexbridge MCAP session log with the `mcap` package and prints
what the Rust test checks: message counts and schema names per topic, the
first frame's seq, the child frames of the first /tf message and the first
/status. JSON channels are parsed as JSON; protobuf channels are decoded
with the FileDescriptorSet their schema carries (the `protobuf` package)."""

import json
import sys

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from mcap.reader import make_reader


def protobuf_class(schema):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def main(path: str) -> None:
    counts, schemas, classes = {}, {}, {}
    first_frame_seq = tf_children = first_status = None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "no summary section"
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema", schema.encoding
                json.loads(schema.data)
                data = json.loads(message.data)
            else:
                assert channel.message_encoding == "protobuf", channel.message_encoding
                assert schema.encoding == "protobuf", schema.encoding
                if schema.id not in classes:
                    classes[schema.id] = protobuf_class(schema)
                m = classes[schema.id].FromString(message.data)
                data = json_format.MessageToDict(m, preserving_proto_field_name=True)
            if channel.topic == "/tracking/frames" and first_frame_seq is None:
                first_frame_seq = data["seq"]
                assert len(data["headMatrix"]) == 16
            if channel.topic == "/tf" and tf_children is None:
                tf_children = [t["child_frame_id"] for t in data["transforms"]]
            if channel.topic == "/status" and first_status is None:
                first_status = data
    json.dump({"counts": counts, "schemas": schemas, "first_frame_seq": first_frame_seq,
               "tf_children": tf_children, "first_status": first_status}, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
