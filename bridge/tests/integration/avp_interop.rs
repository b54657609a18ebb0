//! Interop with the Vision Pro app's gRPC stream: a stand-in server in
//! Python (tests/python/avp_server.py: grpcio, the service compiled from
//! bridge/proto/handtracking.proto) checks the handshake and streams a
//! closing hand the way the app does (139 messages a second, 90 Hz of new
//! data, benchmark and marker messages); `AvpSource` delivers it, the
//! validator drops the repeats as duplicates (never a frozen hand), the
//! fingers' targets rise as the hand closes, and the source reconnects when
//! the server is killed and started again.
//!
//! Skipped without a Python that has `grpc` and `grpc_tools`, except under
//! `CI=true`, where it fails (`make pydeps` installs them).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::ChildStdout;
use std::time::{Duration, Instant};

use dexbridge_bridge::source::avp::AvpSource;
use dexbridge_bridge::source::{FrameSource, Poll};
use dexbridge_bridge::tracking::{DropKind, FrameValidator, ValidatorConfig};
use dexbridge_robot::joints::action_index;

use crate::avp_server::{self, AvpServer};
use crate::common::python_with;
use crate::zenoh_interop::{free_port, retargeter_at_home, write_closing_jsonl, FRAMES};

/// Starts the stand-in server on `port`; its stdout, once it listens.
fn server(py: &Path, frames: &Path, port: u16) -> (AvpServer, BufReader<ChildStdout>) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/avp_server.py");
    avp_server::start(py, &script, frames, port, &[])
}

/// Polls `source` until `n` frames arrived or `within` passed.
fn frames(source: &mut AvpSource, n: usize, within: Duration) -> Vec<Poll> {
    let deadline = Instant::now() + within;
    let mut out = Vec::new();
    while out.len() < n && Instant::now() < deadline {
        match source.poll(0.0, Duration::from_millis(20)).expect("poll") {
            p @ Poll::Frame(_) => out.push(p),
            Poll::Idle => {}
            Poll::End => panic!("a live stream does not end"),
        }
    }
    out
}

#[test]
fn avp_source_streams_a_closing_hand_drops_repeats_and_survives_a_server_restart() {
    let Some(py) = python_with("grpc, grpc_tools") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let jsonl = dir.path().join("closing.jsonl");
    write_closing_jsonl(&jsonl);
    let port = free_port();
    let (child, mut out) = server(&py, &jsonl, port);
    let mut source = AvpSource::open(&format!("127.0.0.1:{port}")).expect("avp source");
    assert_eq!(source.describe(), format!("avp:127.0.0.1:{port}"));

    let (mut retargeter, home) = retargeter_at_home();
    let mut validator = FrameValidator::new(ValidatorConfig::default());
    let mut targets = Vec::new();
    // The recording lasts 40 / 90 s; 1.2 s of stream holds it and the repeats of its last frame.
    let polled = frames(&mut source, 160, Duration::from_secs(20));
    for p in polled {
        let Poll::Frame(inc) = p else { continue };
        let received_s = inc.receive_time_s();
        let frame = inc.decoded.expect("every update decodes");
        let Ok(accepted) = validator.push_received(Ok(frame.clone()), received_s) else {
            continue;
        };
        let hand = accepted.frame.right.as_ref().expect("right hand");
        assert!(accepted.frame.left.is_none());
        if targets.is_empty() {
            retargeter
                .calibrate(hand, &home, frame.capture_time_s)
                .expect("calibrates");
        }
        targets.push(
            retargeter
                .retarget(hand, frame.capture_time_s)
                .expect("retargets"),
        );
    }
    let stats = validator.stats();
    // The recorded frames came through once (a loaded machine may make the
    // server skip some, as the app would); the app's repeats were dropped as
    // duplicates, not taken for a frozen hand.
    assert!(stats.accepted as usize >= FRAMES * 3 / 4, "{stats:?}");
    assert!(stats.dropped.get(DropKind::Duplicate) > 20, "{stats:?}");
    assert_eq!((stats.stale_left, stats.stale_right), (0, 0), "{stats:?}");
    assert!(source.benchmark_messages() > 0);
    for joint in ["index_mcp_joint", "middle_mcp_joint", "ring_pip_joint"] {
        let i = action_index(joint).expect("joint");
        let (first, last) = (targets[0][i], targets[targets.len() - 1][i]);
        assert!(last > first + 0.3, "{joint}: {first} -> {last}");
    }
    let mut line = String::new();
    out.read_line(&mut line).expect("the handshake line");
    let hs: serde_json::Value = serde_json::from_str(&line).expect("JSON");
    assert_eq!(hs["handshake"]["code"], 888.0, "{hs}");
    assert_eq!(hs["handshake"]["version"], 25000.0, "{hs}");
    assert_eq!(hs["handshake"]["ip"], "127.0.0.1", "{hs}");

    // The headset goes away: the source keeps trying and comes back.
    drop(child);
    let gone = Instant::now() + Duration::from_secs(5);
    while source.connected() && Instant::now() < gone {
        let _ = source.poll(0.0, Duration::from_millis(20));
    }
    assert!(!source.connected(), "the lost stream was noticed");
    let (again, _out) = server(&py, &jsonl, port);
    let back = frames(&mut source, 5, Duration::from_secs(15));
    assert_eq!(back.len(), 5, "frames after the restart");
    assert_eq!(source.reconnects(), 1);
    drop(again);
}
