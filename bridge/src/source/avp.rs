//! `--source avp:HOST[:PORT]`: hand tracking straight from the Vision Pro's
//! Tracking Streamer app (Improbable-AI/VisionProTeleop), over its gRPC
//! stream: plaintext HTTP/2 to `HOST:PORT` (default [`DEFAULT_PORT`]),
//! service `handtracking.HandTrackingService`, server-streaming
//! `StreamHandUpdates` ([`proto`]; `bridge/proto/handtracking.proto`).
//!
//! **Handshake.** The request is a [`proto::HandUpdate`] whose head matrix
//! carries [`HANDSHAKE_CODE`] in `m00`, this machine's IPv4 address (the
//! one it reaches the headset from) in `m01`, `m02`, `m03`, `m10`, and
//! [`CLIENT_VERSION`] in `m30` (the app sends only empty updates to a
//! client older than its minimum).
//!
//! **Frames.** Each update is stamped on receipt (the app sends no times):
//! its receipt is the frame's capture time. Head and wrists are world poses,
//! the 25 finger joints wrist-relative (ARKit order, Y-up, as in
//! [`crate::tracking`]), joints 25 and 26 the forearm; matrices past the
//! 27th carry marker or stylus data and are not joints. A hand with an
//! all-zero wrist is not tracked. Updates whose head `m00` is
//! [`BENCHMARK_CODE`] are the app's benchmark messages and are skipped. The
//! app repeats its newest frame (about 139 messages a second carry about
//! 90 Hz of new data): repeats reach the validator, which drops them as
//! `duplicate`, so they never make a hand look frozen.
//!
//! **Connection.** A thread runs the stream; when it fails or ends (the
//! headset left the Wi-Fi, the app closed) it reconnects with a backoff of
//! [`MIN_BACKOFF`] doubling to [`MAX_BACKOFF`], each loss logged and
//! counted ([`AvpSource::reconnects`]); meanwhile no frames come and the
//! safety gate holds the robot. Updates wait in the same bounded, age-limited
//! queue as zenoh's ([`super::zenoh::QUEUE_CAPACITY`],
//! [`super::zenoh::DEFAULT_MAX_QUEUE_AGE`]).

use std::net::{IpAddr, Ipv4Addr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Matrix4;

use super::queue::{arrival_queue, ArrivalQueue, QueueSender};
use super::zenoh::{DEFAULT_MAX_QUEUE_AGE, QUEUE_CAPACITY};
use super::{FrameSource, Poll, SourceError};
use crate::clock::now_ns;
use crate::tracking::frame::{FOREARM_JOINT_COUNT, HAND_JOINT_COUNT};
use crate::tracking::{DropCounts, FrameError, Hand, Side, TrackingFrame};

/// The app's port unless `avp:HOST:PORT` says otherwise.
pub const DEFAULT_PORT: u16 = 12345;

/// The gRPC method the frames stream from.
pub const STREAM_METHOD: &str = "/handtracking.HandTrackingService/StreamHandUpdates";

/// Head `m00` of the handshake request.
pub const HANDSHAKE_CODE: f32 = 888.0;

/// Head `m00` of the app's benchmark messages (not frames).
pub const BENCHMARK_CODE: f32 = 777.0;

/// The client library version the handshake announces (head `m30`); the
/// app streams frames to 20500 and later.
pub const CLIENT_VERSION: f32 = 25000.0;

/// The first wait before reconnecting.
pub const MIN_BACKOFF: Duration = Duration::from_millis(250);

/// The longest wait before reconnecting.
pub const MAX_BACKOFF: Duration = Duration::from_secs(4);

/// How long a connection attempt may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);

/// The app's messages (package `handtracking`), field tags as in its
/// `handtracking.proto`.
pub mod proto {
    /// A 4x4 matrix, row-major: `mRC` is row R, column C (translation in
    /// `m03`, `m13`, `m23`).
    #[derive(Clone, Copy, PartialEq, prost::Message)]
    pub struct Matrix4x4 {
        /// Row 0.
        #[prost(float, tag = "1")]
        pub m00: f32,
        /// Row 0.
        #[prost(float, tag = "2")]
        pub m01: f32,
        /// Row 0.
        #[prost(float, tag = "3")]
        pub m02: f32,
        /// Row 0.
        #[prost(float, tag = "4")]
        pub m03: f32,
        /// Row 1.
        #[prost(float, tag = "5")]
        pub m10: f32,
        /// Row 1.
        #[prost(float, tag = "6")]
        pub m11: f32,
        /// Row 1.
        #[prost(float, tag = "7")]
        pub m12: f32,
        /// Row 1.
        #[prost(float, tag = "8")]
        pub m13: f32,
        /// Row 2.
        #[prost(float, tag = "9")]
        pub m20: f32,
        /// Row 2.
        #[prost(float, tag = "10")]
        pub m21: f32,
        /// Row 2.
        #[prost(float, tag = "11")]
        pub m22: f32,
        /// Row 2.
        #[prost(float, tag = "12")]
        pub m23: f32,
        /// Row 3.
        #[prost(float, tag = "13")]
        pub m30: f32,
        /// Row 3.
        #[prost(float, tag = "14")]
        pub m31: f32,
        /// Row 3.
        #[prost(float, tag = "15")]
        pub m32: f32,
        /// Row 3.
        #[prost(float, tag = "16")]
        pub m33: f32,
    }

    /// A hand's joints.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Skeleton {
        /// Joint poses, wrist-relative (see the module documentation).
        #[prost(message, repeated, tag = "1")]
        pub joint_matrices: Vec<Matrix4x4>,
    }

    /// One hand.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Hand {
        /// The wrist in the world.
        #[prost(message, optional, tag = "1")]
        pub wrist_matrix: Option<Matrix4x4>,
        /// The joints.
        #[prost(message, optional, tag = "2")]
        pub skeleton: Option<Skeleton>,
    }

    /// One update: both hands and the head (also the handshake request).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct HandUpdate {
        /// The left hand.
        #[prost(message, optional, tag = "1")]
        pub left_hand: Option<Hand>,
        /// The right hand.
        #[prost(message, optional, tag = "2")]
        pub right_hand: Option<Hand>,
        /// The head in the world.
        #[prost(message, optional, tag = "3")]
        pub head: Option<Matrix4x4>,
    }
}

use proto::{HandUpdate, Matrix4x4};

/// The handshake request announcing `ip` and [`CLIENT_VERSION`].
pub fn handshake(ip: Ipv4Addr) -> HandUpdate {
    let [a, b, c, d] = ip.octets().map(f32::from);
    HandUpdate {
        head: Some(Matrix4x4 {
            m00: HANDSHAKE_CODE,
            m01: a,
            m02: b,
            m03: c,
            m10: d,
            m30: CLIENT_VERSION,
            ..Matrix4x4::default()
        }),
        ..HandUpdate::default()
    }
}

/// Whether an update is one of the app's benchmark messages.
pub fn is_benchmark(u: &HandUpdate) -> bool {
    u.head.is_some_and(|h| h.m00 == BENCHMARK_CODE)
}

fn matrix(m: &Matrix4x4) -> Matrix4<f32> {
    Matrix4::new(
        m.m00, m.m01, m.m02, m.m03, m.m10, m.m11, m.m12, m.m13, m.m20, m.m21, m.m22, m.m23, m.m30,
        m.m31, m.m32, m.m33,
    )
}

fn hand(h: Option<&proto::Hand>, side: Side) -> Result<Option<Hand>, FrameError> {
    let Some(w) = h.and_then(|h| h.wrist_matrix) else {
        return Ok(None);
    };
    if w == Matrix4x4::default() {
        return Ok(None);
    }
    let joints = h
        .and_then(|h| h.skeleton.as_ref())
        .map_or(&[][..], |s| &s.joint_matrices[..]);
    if joints.len() < HAND_JOINT_COUNT {
        return Err(FrameError::JointCount {
            side,
            got: joints.len(),
            detail: String::new(),
        });
    }
    let fingers = std::array::from_fn(|i| matrix(&joints[i + 1]));
    let mut out = Hand::new(matrix(&w), fingers);
    if joints.len() >= HAND_JOINT_COUNT + FOREARM_JOINT_COUNT {
        out.forearm = Some(std::array::from_fn(|i| {
            matrix(&joints[HAND_JOINT_COUNT + i])
        }));
    }
    Ok(Some(out))
}

/// The tracking frame of an update received at `capture_s` (s), numbered `seq`.
pub fn frame_of(u: &HandUpdate, seq: u64, capture_s: f64) -> Result<TrackingFrame, FrameError> {
    let mut f = TrackingFrame::empty(seq, capture_s);
    if let Some(h) = &u.head {
        f.head = matrix(h);
    }
    f.left = hand(u.left_hand.as_ref(), Side::Left)?;
    f.right = hand(u.right_hand.as_ref(), Side::Right)?;
    Ok(f)
}

/// What the stream thread shares with the source.
#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    connected: AtomicBool,
    reconnects: AtomicU64,
    benchmarks: AtomicU64,
}

/// The Vision Pro app's stream, as a frame source.
pub struct AvpSource {
    addr: String,
    queue: ArrivalQueue<HandUpdate>,
    shared: Arc<Shared>,
}

/// Splits `HOST[:PORT]` (the port defaults to [`DEFAULT_PORT`]).
pub fn parse_addr(s: &str) -> Result<(String, u16), SourceError> {
    let usage = || {
        SourceError::Usage(format!(
            "--source avp:{s}: expected avp:HOST or avp:HOST:PORT (the headset's address)"
        ))
    };
    let (host, port) = match s.rsplit_once(':') {
        Some((h, p)) => (h, p.parse::<u16>().map_err(|_| usage())?),
        None => (s, DEFAULT_PORT),
    };
    if host.is_empty() || host.contains(['/', ' ']) || port == 0 {
        return Err(usage());
    }
    Ok((host.to_string(), port))
}

impl AvpSource {
    /// Starts streaming from the app at `HOST[:PORT]`; the connection is
    /// made (and remade) in the background, so a headset that is not up
    /// yet is waited for.
    pub fn open(addr: &str) -> Result<Self, SourceError> {
        let (host, port) = parse_addr(addr)?;
        let (tx, queue) = arrival_queue(QUEUE_CAPACITY, DEFAULT_MAX_QUEUE_AGE);
        let shared = Arc::new(Shared::default());
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| SourceError::Avp(format!("starting the stream's runtime: {e}")))?;
        let thread_shared = Arc::clone(&shared);
        let (thread_host, addr) = (host.clone(), format!("{host}:{port}"));
        std::thread::Builder::new()
            .name("avp-stream".into())
            .spawn(move || runtime.block_on(stream_forever(thread_host, port, tx, thread_shared)))
            .map_err(|e| SourceError::Avp(format!("starting the stream's thread: {e}")))?;
        tracing::info!("avp: streaming from the Vision Pro app at {addr}");
        Ok(AvpSource {
            addr,
            queue,
            shared,
        })
    }

    /// Streams lost (and reconnected, or being reconnected) so far.
    pub fn reconnects(&self) -> u64 {
        self.shared.reconnects.load(Ordering::Relaxed)
    }

    /// Whether the stream is up now.
    pub fn connected(&self) -> bool {
        self.shared.connected.load(Ordering::Relaxed)
    }

    /// The app's benchmark messages skipped so far.
    pub fn benchmark_messages(&self) -> u64 {
        self.shared.benchmarks.load(Ordering::Relaxed)
    }
}

impl Drop for AvpSource {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
    }
}

impl FrameSource for AvpSource {
    fn poll(&mut self, _now_s: f64, timeout: Duration) -> Result<Poll, SourceError> {
        self.queue
            .poll_frame(timeout, |update, n, received_ns| {
                frame_of(update, n, received_ns as f64 * 1e-9)
            })
            .map_err(|_| SourceError::Avp("the stream's thread stopped".into()))
    }

    fn decode_drops(&self) -> DropCounts {
        DropCounts {
            late: self.queue.late(),
            ..DropCounts::default()
        }
    }

    fn reconnects(&self) -> u64 {
        AvpSource::reconnects(self)
    }

    fn connected(&self) -> Option<bool> {
        Some(AvpSource::connected(self))
    }

    fn describe(&self) -> String {
        format!("avp:{}", self.addr)
    }
}

/// This machine's IPv4 address on the route to `host:port` (what the
/// handshake announces); loopback when there is none.
fn local_ipv4(host: &str, port: u16) -> Ipv4Addr {
    let route = || -> Option<Ipv4Addr> {
        let target = (host, port).to_socket_addrs().ok()?.find(|a| a.is_ipv4())?;
        let socket = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0)).ok()?;
        socket.connect(target).ok()?;
        match socket.local_addr().ok()?.ip() {
            IpAddr::V4(ip) => Some(ip),
            IpAddr::V6(_) => None,
        }
    };
    route().unwrap_or(Ipv4Addr::LOCALHOST)
}

/// Streams from `host:port` until the source is dropped, reconnecting with
/// backoff whenever the stream fails or ends.
async fn stream_forever(host: String, port: u16, tx: QueueSender<HandUpdate>, shared: Arc<Shared>) {
    let mut backoff = MIN_BACKOFF;
    let mut was_connected = false;
    loop {
        let started = Instant::now();
        let result = stream_once(&host, port, &tx, &shared).await;
        let streamed = shared.connected.swap(false, Ordering::Relaxed);
        if shared.stop.load(Ordering::Relaxed) {
            return;
        }
        let why = match result {
            Ok(Ended::SourceDropped) => return,
            Ok(Ended::ByHeadset) => "the headset ended the stream".to_string(),
            Err(e) => e,
        };
        if streamed {
            shared.reconnects.fetch_add(1, Ordering::Relaxed);
            // A stream that ran a while starts the backoff over.
            if started.elapsed() > MAX_BACKOFF {
                backoff = MIN_BACKOFF;
            }
            tracing::warn!(
                "avp: stream from {host}:{port} lost ({why}); reconnecting (the robot holds meanwhile)"
            );
        } else if !was_connected {
            tracing::warn!(
                "avp: no stream from {host}:{port} yet ({why}); is the Tracking Streamer app running? retrying in {:.2} s",
                backoff.as_secs_f64()
            );
        }
        was_connected |= streamed;
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(MAX_BACKOFF);
    }
}

/// How a stream that did not fail ended.
enum Ended {
    /// The source was dropped: stop.
    SourceDropped,
    /// The headset closed the stream.
    ByHeadset,
}

/// One connection: the handshake, then every update into the queue.
async fn stream_once(
    host: &str,
    port: u16,
    tx: &QueueSender<HandUpdate>,
    shared: &Shared,
) -> Result<Ended, String> {
    let uri = format!("http://{host}:{port}");
    let endpoint = tonic::transport::Endpoint::from_shared(uri.clone())
        .map_err(|e| format!("{uri}: {e}"))?
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true);
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| format!("connecting: {}", error_chain(&e)))?;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|e| format!("connecting: {}", error_chain(&e)))?;
    let codec = tonic_prost::ProstCodec::<HandUpdate, HandUpdate>::default();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(STREAM_METHOD);
    let request = tonic::Request::new(handshake(local_ipv4(host, port)));
    let mut stream = grpc
        .server_streaming(request, path, codec)
        .await
        .map_err(|s| format!("the handshake was refused: {}", s.message()))?
        .into_inner();
    shared.connected.store(true, Ordering::Relaxed);
    tracing::info!("avp: connected to {host}:{port}");
    loop {
        let update = match stream.message().await {
            Ok(Some(u)) => u,
            Ok(None) => return Ok(Ended::ByHeadset),
            Err(s) => return Err(s.message().to_string()),
        };
        let received_ns = now_ns();
        if shared.stop.load(Ordering::Relaxed) {
            return Ok(Ended::SourceDropped);
        }
        if is_benchmark(&update) {
            shared.benchmarks.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        if !tx.push(received_ns, update) {
            return Ok(Ended::SourceDropped);
        }
    }
}

/// An error and its causes on one line.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        out.push_str(": ");
        out.push_str(&c.to_string());
        cause = c.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn translation(x: f32, y: f32, z: f32) -> Matrix4x4 {
        Matrix4x4 {
            m00: 1.0,
            m11: 1.0,
            m22: 1.0,
            m33: 1.0,
            m03: x,
            m13: y,
            m23: z,
            ..Matrix4x4::default()
        }
    }

    #[test]
    fn the_handshake_carries_the_code_the_address_and_the_version() {
        let h = handshake(Ipv4Addr::new(10, 0, 0, 12)).head.expect("head");
        assert_eq!(
            (h.m00, h.m01, h.m02, h.m03, h.m10),
            (888.0, 10.0, 0.0, 0.0, 12.0)
        );
        assert_eq!(h.m30, 25000.0);
        // Field tags on the wire: m00 is field 1, m30 field 13 (fixed32).
        let bytes = handshake(Ipv4Addr::new(10, 0, 0, 12)).encode_to_vec();
        let head = &bytes[2..];
        assert_eq!(head[0], (1 << 3) | 5);
        assert_eq!(f32::from_le_bytes(head[1..5].try_into().unwrap()), 888.0);
        assert!(head
            .windows(5)
            .any(|w| w[0] == (13 << 3) | 5
                && f32::from_le_bytes(w[1..5].try_into().unwrap()) == 25000.0));
    }

    #[test]
    fn updates_become_frames_with_world_wrists_and_local_joints() {
        let mut joints: Vec<Matrix4x4> = (0..27)
            .map(|i| translation(0.01 * i as f32, 0.0, 0.0))
            .collect();
        // Marker data past the 27th matrix is not a joint.
        joints.push(Matrix4x4 {
            m00: 666.0,
            ..Matrix4x4::default()
        });
        let u = HandUpdate {
            right_hand: Some(proto::Hand {
                wrist_matrix: Some(translation(0.2, 1.0, -0.4)),
                skeleton: Some(proto::Skeleton {
                    joint_matrices: joints,
                }),
            }),
            left_hand: Some(proto::Hand {
                wrist_matrix: Some(Matrix4x4::default()),
                skeleton: None,
            }),
            head: Some(translation(0.0, 1.6, 0.0)),
        };
        let f = frame_of(&u, 3, 12.5).expect("a frame");
        assert_eq!((f.seq, f.capture_time_s), (3, 12.5));
        assert!(f.left.is_none(), "an all-zero wrist is not tracked");
        let r = f.right.expect("right hand");
        assert_eq!(r.wrist[(0, 3)], 0.2);
        assert_eq!(r.wrist[(1, 3)], 1.0);
        assert!((r.joints[24][(0, 3)] - 0.24).abs() < 1e-6);
        let forearm = r.forearm.expect("forearm");
        assert!((forearm[1][(0, 3)] - 0.26).abs() < 1e-6);
        assert_eq!(f.head[(1, 3)], 1.6);
        // Too few joints: one line naming the hand and the count.
        let short = HandUpdate {
            right_hand: Some(proto::Hand {
                wrist_matrix: Some(translation(0.0, 1.0, 0.0)),
                skeleton: Some(proto::Skeleton {
                    joint_matrices: vec![translation(0.0, 0.0, 0.0); 10],
                }),
            }),
            ..HandUpdate::default()
        };
        let e = frame_of(&short, 1, 0.0).expect_err("10 joints");
        assert!(e.to_string().contains("got 10"), "{e}");
        assert!(is_benchmark(&HandUpdate {
            head: Some(Matrix4x4 {
                m00: 777.0,
                ..Matrix4x4::default()
            }),
            ..HandUpdate::default()
        }));
    }

    #[test]
    fn addresses_parse_with_the_default_port() {
        assert_eq!(
            parse_addr("10.0.0.12").unwrap(),
            ("10.0.0.12".into(), 12345)
        );
        assert_eq!(
            parse_addr("avp.local:9000").unwrap(),
            ("avp.local".into(), 9000)
        );
        for bad in ["", ":12345", "host:x", "host:0", "a b"] {
            let e = parse_addr(bad).expect_err(bad).to_string();
            assert!(e.contains("expected avp:HOST"), "{e}");
        }
    }
}
