"""A Foxglove WebSocket client for the live-view tests (Foxglove's published
ws-protocol, subprotocol foxglove.sdk.v1): connects to a running dexbridge
session, subscribes to the topics asked for, decodes their protobuf messages
with the schemas the server advertises, fetches the robot's URDF through the
asset handler, and prints one JSON summary.

usage: foxglove_client.py URL SECONDS TOPIC... [--asset URI]
"""
import asyncio
import base64
import json
import struct
import sys
import time
import xml.etree.ElementTree as ET

import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

MESSAGE_DATA = 0x01
FETCH_ASSET_RESPONSE = 0x04


def message_class(channel):
    """The protobuf message class of an advertised channel."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def run(url, seconds, topics, asset):
    out = {"topics": {}, "asset": None}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        channels, classes, subs = {}, {}, {}
        deadline = time.monotonic() + seconds
        first = {}
        if asset:
            await ws.send(json.dumps({"op": "fetchAsset", "uri": asset, "requestId": 7}))
        while time.monotonic() < deadline:
            try:
                raw = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                # The time is up, or the session ended.
                break
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                        if ch["topic"] in topics and ch["topic"] not in subs.values():
                            sub = len(subs) + 1
                            subs[sub] = ch["topic"]
                            classes[sub] = message_class(ch)
                            new.append({"id": sub, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            op = raw[0]
            if op == MESSAGE_DATA:
                sub, _log_time = struct.unpack_from("<IQ", raw, 1)
                topic = subs[sub]
                m = classes[sub].FromString(raw[13:])
                t = out["topics"].setdefault(topic, {"count": 0})
                t["count"] += 1
                first.setdefault(topic, time.monotonic())
                t["last"] = summarize(topic, m)
                if topic == "/scene":
                    # Static entities come only now and then: keep all seen.
                    t.setdefault("entities", {}).update(t["last"]["entities"])
                t["span_s"] = time.monotonic() - first[topic]
            elif op == FETCH_ASSET_RESPONSE:
                request, status, err_len = struct.unpack_from("<IBI", raw, 1)
                err = raw[10 : 10 + err_len].decode()
                data = raw[10 + err_len :]
                entry = {"request": request, "status": status, "error": err, "bytes": len(data)}
                if status == 0:
                    root = ET.fromstring(data)
                    entry["robot"] = root.get("name")
                    entry["links"] = len(root.findall("link"))
                    entry["joints"] = len(root.findall("joint"))
                out["asset"] = entry
    for t in out["topics"].values():
        t["rate_hz"] = (t["count"] - 1) / t["span_s"] if t.get("span_s") else 0.0
    print(json.dumps(out))


def summarize(topic, m):
    """A few decoded fields of a message, to check it made sense."""
    if topic == "/tf":
        return {
            "transforms": len(m.transforms),
            "children": [t.child_frame_id for t in m.transforms][:40],
            "parents": {t.child_frame_id: t.parent_frame_id for t in m.transforms},
        }
    if topic == "/scene":
        return {
            "entities": {e.id: {"cubes": len(e.cubes), "spheres": len(e.spheres), "lines": len(e.lines)} for e in m.entities}
        }
    return json_format.MessageToDict(m, preserving_proto_field_name=True)


def main():
    args = sys.argv[1:]
    asset = None
    if "--asset" in args:
        i = args.index("--asset")
        asset = args[i + 1]
        del args[i : i + 2]
    url, seconds, topics = args[0], float(args[1]), args[2:]
    asyncio.run(run(url, seconds, topics, asset))


if __name__ == "__main__":
    main()
