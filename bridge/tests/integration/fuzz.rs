//! The frame intake fuzzed as a stream: stretches of good frames of every
//! encoding (the forwarder's JSON, the Tracking Streamer app's JSON,
//! binary) between bursts of random bytes, mutated JSON of both joint-name
//! sets, oversized payloads and hostile timestamps, through the decoder and
//! validator the sources use. Nothing may panic, every payload is accounted
//! for, and after every burst the stream is accepted again within a few
//! good frames.

use std::panic::{catch_unwind, AssertUnwindSafe};

use dexbridge_bridge::source::decode_payload;
use dexbridge_bridge::tracking::binary::{self, MatrixFormat};
use dexbridge_bridge::tracking::json::write_frame;
use dexbridge_bridge::tracking::{
    FrameValidator, Hand, TrackingFrame, ValidatorConfig, MAX_FRAME_BYTES,
};
use nalgebra::Matrix4;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::app_recording::{app_line, AppFrame, AppHand, Missing};
use crate::common::mutate;

/// Payloads per fuzzed stream.
const STREAM_LEN: usize = 400;
/// Frame period of the simulated headset (s).
const PERIOD_S: f64 = 1.0 / 90.0;

/// A hostile payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
enum Hostile {
    RandomBytes,
    MutatedForwarderJson,
    MutatedAppJson,
    Oversized,
    /// Stamped an hour ahead.
    FarFuture,
    /// Stamped half a second back.
    SmallBackwardStep,
    /// The sender's clock restarts at 0 (a new recording, a rebooted headset).
    ClockRestart,
    /// The sender's clock steps an hour ahead and stays there.
    ClockStepAhead,
    /// Timestamps no clock gives: 1e300, negative, NaN-like text.
    AbsurdTime,
}

const HOSTILE: [Hostile; 9] = [
    Hostile::RandomBytes,
    Hostile::MutatedForwarderJson,
    Hostile::MutatedAppJson,
    Hostile::Oversized,
    Hostile::FarFuture,
    Hostile::SmallBackwardStep,
    Hostile::ClockRestart,
    Hostile::ClockStepAhead,
    Hostile::AbsurdTime,
];

/// A right hand near `x` with a little motion, so consecutive frames are
/// neither duplicates nor jumps.
fn hand(x: f32) -> Hand {
    let mut wrist = Matrix4::identity();
    wrist[(0, 3)] = 0.3 + x;
    wrist[(1, 3)] = 1.1;
    wrist[(2, 3)] = -0.2;
    let mut fingers = [Matrix4::identity(); 24];
    for (i, j) in fingers.iter_mut().enumerate() {
        j[(0, 3)] = 0.01 * (i % 5) as f32;
        j[(2, 3)] = -0.02 * (i / 5 + 1) as f32;
    }
    Hand::new(wrist, fingers)
}

fn frame(seq: u64, t: f64) -> TrackingFrame {
    let mut f = TrackingFrame::empty(seq, t);
    // Never the same payload twice.
    f.head[(1, 3)] = 1.6 + 1e-4 * (seq % 1000) as f32;
    f.right = Some(hand(0.002 * (t * 3.0).sin() as f32));
    f
}

fn app_json(f: &TrackingFrame) -> String {
    let h = f.right.as_ref().expect("right hand");
    app_line(
        &AppFrame {
            timestamp: f.capture_time_s,
            system_time: 1.765e9 + f.capture_time_s,
            head: f.head,
            left: None,
            right: Some(AppHand {
                wrist: h.wrist,
                fingers: std::array::from_fn(|i| h.joints[i + 1]),
                forearm_wrist: None,
                forearm_arm: None,
            }),
            video_frame_index: f.seq as i64,
            video_width: 1920,
            video_height: 1080,
        },
        Missing::Null,
    )
}

/// What one fuzzed stream did.
#[derive(Default)]
struct Tally {
    payloads: u64,
    panics: u64,
    hostile: std::collections::BTreeMap<String, u64>,
    /// Good frames it took to accept one again, after each burst (one that
    /// another burst interrupted is not counted).
    recoveries: Vec<u64>,
}

/// Runs one seeded stream through decoding and validation.
fn stream(seed: u64, v: &mut FrameValidator, tally: &mut Tally) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Sender clock = receive clock + offset; the offset changes when the
    // sender's clock restarts or steps.
    let mut offset = rng.random_range(-1e4..1e4);
    let mut pending: Option<u64> = None;
    let (mut burst_left, mut good_left) = (0u32, 0u32);
    for i in 0..STREAM_LEN {
        let recv = 100.0 + i as f64 * PERIOD_S;
        let seq = seed * 10_000 + i as u64 + 1;
        let good = frame(seq, recv + offset);
        if good_left == 0 && burst_left == 0 {
            // A burst of hostile payloads, then a stretch of good frames.
            burst_left = rng.random_range(1..=3);
            good_left = rng.random_range(10..30);
        }
        let hostile_now = i >= 20 && burst_left > 0;
        let payload: Vec<u8> = if !hostile_now {
            good_left = good_left.saturating_sub(1);
            match rng.random_range(0..3) {
                0 => write_frame(&good).into_bytes(),
                1 => app_json(&good).into_bytes(),
                _ => binary::encode(&good, MatrixFormat::Affine12),
            }
        } else {
            burst_left -= 1;
            let h = HOSTILE[rng.random_range(0..HOSTILE.len())];
            *tally.hostile.entry(format!("{h:?}")).or_default() += 1;
            // Recovery is counted from the last burst.
            pending = Some(0);
            match h {
                Hostile::RandomBytes => {
                    let n = rng.random_range(0..2000);
                    (0..n).map(|_| rng.random()).collect()
                }
                Hostile::MutatedForwarderJson => mutate(&mut rng, write_frame(&good).into_bytes()),
                Hostile::MutatedAppJson => mutate(&mut rng, app_json(&good).into_bytes()),
                Hostile::Oversized => {
                    let mut v: serde_json::Value =
                        serde_json::from_str(&write_frame(&good)).expect("own JSON");
                    v["pad"] = json!("x".repeat(MAX_FRAME_BYTES));
                    v.to_string().into_bytes()
                }
                Hostile::FarFuture => write_frame(&frame(seq, recv + offset + 3600.0)).into_bytes(),
                Hostile::SmallBackwardStep => {
                    write_frame(&frame(seq, recv + offset - 0.5)).into_bytes()
                }
                Hostile::ClockRestart => {
                    offset = -recv;
                    write_frame(&frame(seq, recv + offset)).into_bytes()
                }
                Hostile::ClockStepAhead => {
                    offset += 3600.0;
                    write_frame(&frame(seq, recv + offset)).into_bytes()
                }
                Hostile::AbsurdTime => {
                    let t = ["1e300", "-5", "1e999", "\"NaN\""][rng.random_range(0..4)];
                    let mut v: serde_json::Value =
                        serde_json::from_str(&write_frame(&good)).expect("own JSON");
                    v["timestamp"] = serde_json::from_str(t).unwrap_or(json!(t));
                    v.to_string().into_bytes()
                }
            }
        };
        let is_good = pending.is_none() || payload_is(&payload, &good);
        tally.payloads += 1;
        let accepted = catch_unwind(AssertUnwindSafe(|| {
            v.push_received(decode_payload(&payload, seq), recv).is_ok()
        }));
        let accepted = accepted.unwrap_or_else(|_| {
            tally.panics += 1;
            false
        });
        if let Some(n) = pending.as_mut() {
            if is_good {
                *n += 1;
                if accepted {
                    tally.recoveries.push(*n);
                    pending = None;
                }
            }
        }
    }
}

/// Whether `payload` is an encoding of `good` (not a hostile payload).
fn payload_is(payload: &[u8], good: &TrackingFrame) -> bool {
    payload == write_frame(good).as_bytes()
        || payload == app_json(good).as_bytes()
        || payload == binary::encode(good, MatrixFormat::Affine12).as_slice()
}

#[test]
fn a_fuzzed_frame_stream_never_panics_and_every_hostile_payload_is_recovered_from() {
    let cases = crate::figures::cases(40);
    let config = ValidatorConfig::default();
    let mut tally = Tally::default();
    let (mut accepted, mut dropped) = (0, 0);
    for seed in 0..cases as u64 {
        // A fresh validator per stream, as a fresh session has.
        let mut v = FrameValidator::new(config.clone());
        stream(seed, &mut v, &mut tally);
        accepted += v.stats().accepted;
        dropped += v.stats().dropped.total();
    }
    assert_eq!(tally.panics, 0);
    assert_eq!(accepted + dropped, tally.payloads);
    let max = tally.recoveries.iter().copied().max().unwrap_or(0);
    // A backward step shorter than `time_reset_s` is waited out (the frames
    // are out of order until the clock passes the last accepted one); a
    // longer jump starts a new time base after `time_reset_frames` frames.
    let bound =
        (config.time_reset_s / PERIOD_S).ceil() as u64 + config.time_reset_frames as u64 + 2;
    assert!(
        max <= bound,
        "a recovery took {max} good frames (bound {bound})"
    );
    assert!(tally.recoveries.len() as u64 >= cases as u64 * 10);
    let mean = tally.recoveries.iter().sum::<u64>() as f64 / tally.recoveries.len() as f64;
    crate::figures::report(
        "fuzz_frames",
        json!({
            "streams": cases,
            "payloads": tally.payloads,
            "hostile_by_kind": tally.hostile,
            "panics": tally.panics,
            "accepted": accepted,
            "dropped": dropped,
            "recoveries": tally.recoveries.len(),
            "good_frames_to_recover_max": max,
            "good_frames_to_recover_mean": mean,
            "recovery_bound": bound,
        }),
    );
}
