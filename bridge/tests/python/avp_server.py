"""A stand-in for the Vision Pro Tracking Streamer app's gRPC server, for
the `--source avp:` tests: serves handtracking.HandTrackingService on
127.0.0.1:PORT (grpcio, the service compiled from bridge/proto/handtracking.proto
with grpcio-tools), checks each client's handshake and streams a JSONL
recording the way the app does: RATE messages a second carrying NEW_HZ of
new data (the rest repeat the newest frame), a benchmark message (head m00
= 777) every 40 messages, and marker matrices (m00 = 666) after the right
hand's 27 joints (a recording without the forearm joints gets a
straight forearm). After the recording it repeats its last frame until the
client leaves. Prints one JSON line per handshake to stdout.

usage: avp_server.py FRAMES.jsonl PORT [--rate 139] [--new-hz 90] [--lead S]
"""
import argparse
import json
import shutil
import sys
import tempfile
import time
from concurrent import futures
from pathlib import Path

import grpc
from grpc_tools import protoc

PROTO = Path(__file__).resolve().parents[2] / "proto" / "handtracking.proto"
JOINTS = [
    "wrist", "thumbKnuckle", "thumbIntermediateBase", "thumbIntermediateTip", "thumbTip",
    "indexFingerMetacarpal", "indexFingerKnuckle", "indexFingerIntermediateBase",
    "indexFingerIntermediateTip", "indexFingerTip", "middleFingerMetacarpal",
    "middleFingerKnuckle", "middleFingerIntermediateBase", "middleFingerIntermediateTip",
    "middleFingerTip", "ringFingerMetacarpal", "ringFingerKnuckle", "ringFingerIntermediateBase",
    "ringFingerIntermediateTip", "ringFingerTip", "littleFingerMetacarpal", "littleFingerKnuckle",
    "littleFingerIntermediateBase", "littleFingerIntermediateTip", "littleFingerTip",
    "forearmWrist", "forearmArm",
]
IDENTITY = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]


def compiled():
    out = tempfile.mkdtemp(prefix="avp-proto-")
    rc = protoc.main(["protoc", f"-I{PROTO.parent}", f"--python_out={out}",
                      f"--grpc_python_out={out}", str(PROTO)])
    if rc != 0:
        sys.exit(f"avp_server: protoc failed on {PROTO}")
    sys.path.insert(0, out)
    import handtracking_pb2 as pb
    import handtracking_pb2_grpc as pbg
    # Imported modules live on in memory: the generated files can go now,
    # so that a server the test kills leaves nothing in the temp folder.
    sys.path.remove(out)
    shutil.rmtree(out)
    return pb, pbg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("frames")
    ap.add_argument("port", type=int)
    ap.add_argument("--rate", type=float, default=139.0)
    ap.add_argument("--new-hz", type=float, default=90.0)
    ap.add_argument("--lead", type=float, default=0.0,
                    help="seconds of the first frame, held still (0.1 mm of tremor), before the recording")
    args = ap.parse_args()
    pb, pbg = compiled()

    def matrix(col_major):
        m = pb.Matrix4x4()
        for r in range(4):
            for c in range(4):
                setattr(m, f"m{r}{c}", col_major[c * 4 + r])
        return m

    def hand(obj, markers):
        if obj is None:
            return None
        h = pb.Hand(wristMatrix=matrix(obj["wrist"]))
        # 27 joints, as the app sends: the first is the wrist itself
        # (wrist-relative); a recording without the forearm gets one along
        # the wrist's -x.
        forearm = {"forearmWrist": IDENTITY,
                   "forearmArm": IDENTITY[:12] + [-0.25, 0.0, 0.0, 1.0]}
        h.skeleton.jointMatrices.append(matrix(IDENTITY))
        for name in JOINTS[1:]:
            h.skeleton.jointMatrices.append(matrix(obj.get(name) or forearm[name]))
        for _ in range(markers):
            h.skeleton.jointMatrices.append(pb.Matrix4x4(m00=666.0))
        return h

    updates = []
    for line in Path(args.frames).read_text().splitlines():
        f = json.loads(line)
        u = pb.HandUpdate(Head=matrix(f["headMatrix"]))
        for key, field, markers in (("leftHand", "left_hand", 0), ("rightHand", "right_hand", 3)):
            h = hand(f.get(key), markers)
            if h is not None:
                getattr(u, field).CopyFrom(h)
        updates.append(u)
    # The lead: the first frame with a tremor of the wrist, so each is new data.
    lead = []
    for k in range(int(args.lead * args.new_hz)):
        u = pb.HandUpdate()
        u.CopyFrom(updates[0])
        if u.HasField("right_hand"):
            u.right_hand.wristMatrix.m03 += 1e-4 * ((k % 4) - 1.5)
        lead.append(u)
    updates = lead + updates

    class Service(pbg.HandTrackingServiceServicer):
        def StreamHandUpdates(self, request, context):
            head = request.Head
            ip = ".".join(str(int(v)) for v in (head.m01, head.m02, head.m03, head.m10))
            try:
                print(json.dumps({"handshake": {"code": head.m00, "ip": ip, "version": head.m30}}), flush=True)
            except OSError:
                pass  # nobody reads stdout any more: stream on
            if head.m00 != 888.0 or head.m30 < 20500:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION, "bad handshake")
            start = time.monotonic()
            sent = 0
            while context.is_active():
                if sent % 40 == 39:
                    yield pb.HandUpdate(Head=pb.Matrix4x4(m00=777.0))
                k = min(int((time.monotonic() - start) * args.new_hz), len(updates) - 1)
                yield updates[k]
                sent += 1
                time.sleep(max(0.0, start + sent / args.rate - time.monotonic()))

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pbg.add_HandTrackingServiceServicer_to_server(Service(), server)
    if server.add_insecure_port(f"127.0.0.1:{args.port}") == 0:
        sys.exit(f"avp_server: cannot listen on 127.0.0.1:{args.port}")
    server.start()
    print(json.dumps({"listening": args.port}), flush=True)
    server.wait_for_termination()


if __name__ == "__main__":
    main()
