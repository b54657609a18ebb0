//! Tracking frame tests: JSON and binary round trips, every drop reason
//! counted, random bytes and mutated JSON never panicking, JSONL replay with
//! malformed and oversized lines, the Tracking Streamer app's own
//! recordings, the Z-up conversion, duplicates and stale hands, future
//! frames and time-base resets, bounded replay pacing, crafted MCAP files.

use dexbridge_bridge::tracking::binary::{self, MatrixFormat};
use dexbridge_bridge::tracking::json::{parse_frame, write_frame};
use dexbridge_bridge::tracking::jsonl::JsonlReader;
use dexbridge_bridge::tracking::{
    y_up_to_z_up, DropCounts, DropKind, DropReason, FrameError, FrameValidator, Hand, HandStatus,
    Side, TrackingFrame, ValidatorConfig, JOINT_NAMES, MAX_FRAME_BYTES,
};
use nalgebra::{Matrix4, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Read;
use std::time::Duration;

fn pose(rng: &mut ChaCha8Rng, centre: [f32; 3], spread: f32) -> Matrix4<f32> {
    let q = UnitQuaternion::from_euler_angles(
        rng.random_range(-3.0..3.0f32),
        rng.random_range(-1.5..1.5f32),
        rng.random_range(-3.0..3.0f32),
    );
    let t = Vector3::new(
        centre[0] + rng.random_range(-spread..spread),
        centre[1] + rng.random_range(-spread..spread),
        centre[2] + rng.random_range(-spread..spread),
    );
    Translation3::from(t).to_homogeneous() * q.to_homogeneous()
}

fn hand(rng: &mut ChaCha8Rng, x: f32, forearm: bool) -> Hand {
    let wrist = pose(rng, [x, 1.0, -0.4], 0.05);
    let fingers = std::array::from_fn(|_| pose(rng, [0.0, 0.05, 0.0], 0.05));
    let mut h = Hand::new(wrist, fingers);
    if forearm {
        h.forearm = Some([
            pose(rng, [0.0, 0.0, 0.0], 0.01),
            pose(rng, [0.0, 0.0, 0.25], 0.02),
        ]);
    }
    h
}

fn frame(rng: &mut ChaCha8Rng, seq: u64, t: f64) -> TrackingFrame {
    TrackingFrame {
        seq,
        capture_time_s: t,
        head: pose(rng, [0.0, 1.6, 0.0], 0.05),
        left: Some(hand(rng, -0.2, false)),
        right: Some(hand(rng, 0.2, seq.is_multiple_of(2))),
    }
}

#[test]
fn json_round_trip_is_exact() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for i in 0..50 {
        let mut f = frame(&mut rng, i, 100.0 + i as f64 / 90.0);
        if i.is_multiple_of(3) {
            f.left = None;
        }
        if i.is_multiple_of(5) {
            f.right = None;
        }
        let text = write_frame(&f);
        assert_eq!(parse_frame(&text, 0), Ok(f));
    }
}

#[test]
fn json_accepts_recording_lines_without_seq_and_with_null_hands() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let f = frame(&mut rng, 0, 3.5);
    let mut v: serde_json::Value = serde_json::from_str(&write_frame(&f)).expect("own output");
    let obj = v.as_object_mut().expect("object");
    obj.remove("seq");
    obj.insert("rightHand".into(), serde_json::Value::Null);
    obj.remove("leftHand");
    obj.insert("extra".into(), serde_json::json!("ignored"));
    let parsed = parse_frame(&v.to_string(), 42).expect("parses");
    assert_eq!(parsed.seq, 42);
    assert_eq!(parsed.capture_time_s, 3.5);
    assert_eq!(parsed.head, f.head);
    assert!(parsed.left.is_none() && parsed.right.is_none());
}

#[test]
fn binary_round_trip_both_formats() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for i in 0..50 {
        let mut f = frame(&mut rng, u64::MAX - i, -5.0 + i as f64);
        if i % 4 == 1 {
            f.left = None;
        }
        for format in [MatrixFormat::Affine12, MatrixFormat::Full16] {
            let bytes = binary::encode(&f, format);
            assert_eq!(bytes.len(), binary::encoded_len(&f, format));
            assert_eq!(binary::decode(&bytes), Ok(f.clone()), "{format:?}");
        }
    }
}

#[test]
fn json_and_binary_carry_the_same_frame() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let f = frame(&mut rng, 12, 7.25);
    let via_json = parse_frame(&write_frame(&f), 0).expect("json");
    let via_binary = binary::decode(&binary::encode(&via_json, MatrixFormat::Affine12));
    assert_eq!(via_binary, Ok(f.clone()));
    assert_eq!(write_frame(&via_binary.expect("binary")), write_frame(&f));
}

#[test]
fn binary_affine12_implies_the_last_row_full16_keeps_it() {
    let mut f = TrackingFrame::empty(1, 1.0);
    f.head[(3, 0)] = 0.5;
    let a = binary::decode(&binary::encode(&f, MatrixFormat::Affine12)).expect("decodes");
    assert_eq!(a.head, Matrix4::identity());
    let b = binary::decode(&binary::encode(&f, MatrixFormat::Full16)).expect("decodes");
    assert_eq!(b.head[(3, 0)], 0.5);
}

#[test]
fn random_bytes_never_panic_the_binary_decoder() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let good = binary::encode(&frame(&mut rng, 7, 1.0), MatrixFormat::Affine12);
    let mut validator = FrameValidator::default();
    let n = 5000u64;
    for i in 0..n {
        let bytes: Vec<u8> = if i.is_multiple_of(2) {
            let len = rng.random_range(0..3000);
            let mut b: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            if i.is_multiple_of(4) && b.len() >= 6 {
                b[..4].copy_from_slice(&binary::MAGIC);
                b[4] = binary::VERSION;
                b[5] &= 0x1f;
            }
            b
        } else {
            let mut b = good.clone();
            for _ in 0..rng.random_range(1..8) {
                let at = rng.random_range(0..b.len());
                b[at] = rng.random();
            }
            if i.is_multiple_of(3) {
                b.truncate(rng.random_range(0..b.len()));
            }
            b
        };
        let _ = validator.push_decoded(binary::decode(&bytes));
    }
    let s = validator.stats();
    assert_eq!(s.accepted + s.dropped.total(), n);
    assert!(s.dropped.malformed > 0);
}

#[test]
fn mutated_json_never_panics_and_every_frame_is_accounted_for() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let text = write_frame(&frame(&mut rng, 1, 1.0)).into_bytes();
    let mut validator = FrameValidator::default();
    let n = 3000;
    for i in 0..n {
        let b = crate::common::mutate(&mut rng, text.clone());
        let s = String::from_utf8_lossy(&b);
        let _ = validator.push_decoded(parse_frame(&s, i));
    }
    let s = validator.stats();
    assert_eq!(s.accepted + s.dropped.total(), n);
    assert!(s.dropped.malformed > 0);
}

fn json_with(f: &TrackingFrame, edit: impl FnOnce(&mut serde_json::Value)) -> String {
    let mut v: serde_json::Value = serde_json::from_str(&write_frame(f)).expect("own output");
    edit(&mut v);
    v.to_string()
}

#[test]
fn each_bad_frame_kind_is_counted() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut v = FrameValidator::new(ValidatorConfig::default());
    let base = frame(&mut rng, 0, 10.0);
    assert!(v.push(base.clone()).is_ok());
    let mut t = 10.0;
    let mut next = |f: &TrackingFrame| {
        t += 0.011;
        let mut g = f.clone();
        g.capture_time_s = t;
        g
    };

    // Decode-level reasons, through JSON.
    let e = v.push_decoded(parse_frame("{\"timestamp\": 1,", 0));
    assert_eq!(e.map_err(|r| r.kind()), Err(DropKind::Malformed));
    let unknown = json_with(&next(&base), |j| {
        let h = j["leftHand"].as_object_mut().expect("hand");
        h.insert("indexTip".into(), h["wrist"].clone());
    });
    let e = v.push_decoded(parse_frame(&unknown, 0)).unwrap_err();
    assert_eq!(e.to_string(), "leftHand: unknown joint \"indexTip\"");
    let missing = json_with(&next(&base), |j| {
        j["rightHand"]
            .as_object_mut()
            .expect("hand")
            .remove("thumbTip");
    });
    let e = v.push_decoded(parse_frame(&missing, 0)).unwrap_err();
    assert!(matches!(
        e,
        DropReason::Decode(FrameError::JointCount {
            side: Side::Right,
            ..
        })
    ));
    assert!(e.to_string().contains("missing thumbTip"), "{e}");
    let half_forearm = json_with(&next(&base), |j| {
        let h = j["leftHand"].as_object_mut().expect("hand");
        h.insert("forearmArm".into(), h["wrist"].clone());
    });
    assert_eq!(
        v.push_decoded(parse_frame(&half_forearm, 0))
            .map_err(|r| r.kind()),
        Err(DropKind::JointSet)
    );

    // Overflowing f32 in JSON becomes infinite: non-finite.
    let overflow = json_with(&next(&base), |j| {
        j["headMatrix"][13] = serde_json::json!(1e39)
    });
    assert_eq!(
        v.push_decoded(parse_frame(&overflow, 0))
            .map_err(|r| r.kind()),
        Err(DropKind::NonFinite)
    );
    let mut nan = next(&base);
    nan.right.as_mut().expect("hand").joints[7][(2, 1)] = f32::NAN;
    let e = v.push_decoded(binary::decode(&binary::encode(
        &nan,
        MatrixFormat::Affine12,
    )));
    assert_eq!(
        e.unwrap_err().to_string(),
        "rightHand.indexFingerIntermediateBase: non-finite value"
    );

    let mut scaled = next(&base);
    scaled.left.as_mut().expect("hand").joints[3] *= 1.01;
    assert_eq!(
        v.push(scaled).map_err(|r| r.kind()),
        Err(DropKind::NotRotation)
    );
    let mut sheared = next(&base);
    sheared.head[(0, 1)] += 0.01;
    assert_eq!(
        v.push(sheared).map_err(|r| r.kind()),
        Err(DropKind::NotRotation)
    );

    let mut far = next(&base);
    far.head[(2, 3)] = 3.5;
    assert_eq!(
        v.push(far).map_err(|r| r.kind()),
        Err(DropKind::AbsurdPosition)
    );
    let mut long_finger = next(&base);
    long_finger.right.as_mut().expect("hand").joints[9][(0, 3)] = 0.8;
    assert_eq!(
        v.push(long_finger).map_err(|r| r.kind()),
        Err(DropKind::AbsurdPosition)
    );

    let mut jump = next(&base);
    jump.left.as_mut().expect("hand").wrist[(0, 3)] += 0.45;
    let e = v.push(jump).unwrap_err();
    assert!(
        matches!(
            e,
            DropReason::WristJump {
                side: Side::Left,
                ..
            }
        ),
        "{e}"
    );

    let dup = next(&base);
    assert_eq!(v.push(dup).map_err(|r| r.kind()), Err(DropKind::Duplicate));

    let mut old = base.clone();
    old.capture_time_s = 9.0;
    old.head[(0, 3)] += 0.01;
    assert_eq!(v.push(old).map_err(|r| r.kind()), Err(DropKind::OutOfOrder));

    let expected = DropCounts {
        malformed: 1,
        joint_set: 3,
        non_finite: 2,
        not_rotation: 2,
        absurd_position: 2,
        wrist_jump: 1,
        duplicate: 1,
        out_of_order: 1,
        ..DropCounts::default()
    };
    assert_eq!(*v.drops(), expected);
    assert_eq!(v.stats().accepted, 1);
    let json = serde_json::to_value(v.stats()).expect("serialises");
    assert_eq!(json["dropped"]["joint_set"], 3);
    assert_eq!(json["accepted"], 1);

    // The stream goes on: a good, moved frame is still accepted.
    let mut good = next(&base);
    good.head[(0, 3)] += 0.01;
    assert!(v.push(good).is_ok());
}

#[test]
fn wrist_jump_is_reacquired_after_the_window() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut v = FrameValidator::default();
    let f0 = frame(&mut rng, 0, 0.0);
    assert!(v.push(f0.clone()).is_ok());
    let mut moved = f0.clone();
    moved.right.as_mut().expect("hand").wrist[(1, 3)] -= 0.6;
    for i in 1..=30 {
        let mut g = moved.clone();
        g.capture_time_s = i as f64 / 90.0;
        g.head[(0, 3)] = 0.001 * i as f32;
        let r = v.push(g);
        if i as f64 / 90.0 <= 0.25 {
            assert_eq!(
                r.map_err(|e| e.kind()),
                Err(DropKind::WristJump),
                "frame {i}"
            );
        } else {
            assert!(r.is_ok(), "frame {i} should re-acquire the hand");
            break;
        }
    }
}

#[test]
fn duplicates_are_dropped_whatever_their_timestamp() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut v = FrameValidator::default();
    let f = frame(&mut rng, 5, 1.0);
    assert!(v.push(f.clone()).is_ok());
    let mut resent = f.clone();
    resent.seq = 6;
    resent.capture_time_s = 1.011;
    assert_eq!(
        v.push(resent),
        Err(DropReason::Duplicate { previous_seq: 5 })
    );
    let mut changed = f;
    changed.capture_time_s = 1.022;
    changed.head[(1, 3)] += 0.001;
    assert!(v.push(changed).is_ok());
    assert_eq!(v.drops().duplicate, 1);
}

#[test]
fn a_frozen_hand_is_flagged_stale_and_the_other_flows() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut v = FrameValidator::default();
    let f0 = frame(&mut rng, 0, 0.0);
    let mut statuses = Vec::new();
    for i in 0..30u64 {
        let t = i as f64 / 90.0;
        let mut f = f0.clone();
        f.seq = i;
        f.capture_time_s = t;
        f.head[(0, 3)] = 0.001 * i as f32;
        // Right hand moves every frame; left is frozen from frame 0 on.
        f.right.as_mut().expect("hand").wrist[(0, 3)] += 0.002 * i as f32;
        let a = v.push(f).expect("accepted");
        assert_eq!(a.right, HandStatus::Live);
        statuses.push((t, a.left));
    }
    for (t, s) in &statuses {
        match s {
            HandStatus::Live => assert!(*t <= 0.15, "live at {t}"),
            HandStatus::Stale { frozen_s } => {
                assert!(*t > 0.15);
                assert!((frozen_s - t).abs() < 1e-9);
            }
            HandStatus::Absent => panic!("left hand present"),
        }
    }
    let stale = statuses
        .iter()
        .filter(|(_, s)| matches!(s, HandStatus::Stale { .. }))
        .count();
    assert!(stale > 10);
    assert_eq!(v.stats().stale_left, stale as u64);
    assert_eq!(v.stats().stale_right, 0);

    // The left hand moves again: live at once; losing it: absent.
    let mut f = f0.clone();
    f.capture_time_s = 1.0;
    f.left.as_mut().expect("hand").joints[4][(0, 3)] += 0.001;
    assert_eq!(v.push(f.clone()).expect("accepted").left, HandStatus::Live);
    f.capture_time_s = 1.011;
    f.left = None;
    assert_eq!(
        v.push(f).expect("accepted").status(Side::Left),
        HandStatus::Absent
    );
}

#[test]
fn jsonl_skips_malformed_lines_with_their_numbers() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let good: Vec<String> = (0..4)
        .map(|i| {
            let mut f = frame(&mut rng, 0, 50.0 + i as f64 * 0.5);
            f.seq = 0;
            json_with(&f, |j| {
                j.as_object_mut().expect("object").remove("seq");
            })
        })
        .collect();
    let bad_joint = json_with(&frame(&mut rng, 0, 1.0), |j| {
        j["leftHand"].as_object_mut().expect("hand").remove("wrist");
    });
    let mut text = String::new();
    text += &good[0];
    text += "\n{not json\n";
    text += &good[1];
    text += "\n\n";
    text += &bad_joint;
    text += "\n[1,2,3]\n";
    text += &good[2];
    text += "\n";
    text += &good[3]; // no trailing newline
    let mut bytes = text.into_bytes();
    bytes.extend_from_slice(b"\n\xff\xfe\n");

    let mut reader = JsonlReader::new(&bytes[..]);
    let frames: Vec<_> = reader.by_ref().map(|r| r.expect("no I/O error")).collect();
    let lines: Vec<usize> = frames.iter().map(|f| f.line).collect();
    assert_eq!(lines, vec![1, 3, 7, 8]);
    let seqs: Vec<u64> = frames.iter().map(|f| f.frame.seq).collect();
    assert_eq!(seqs, vec![1, 3, 7, 8]);
    let offsets: Vec<f64> = frames.iter().map(|f| f.offset_s).collect();
    assert_eq!(offsets, vec![0.0, 0.5, 1.0, 1.5]);

    assert_eq!(reader.skipped_count(), 4);
    assert_eq!(reader.counts().malformed, 3);
    assert_eq!(reader.counts().joint_set, 1);
    let msgs: Vec<String> = reader.skipped().iter().map(|s| s.to_string()).collect();
    assert!(msgs[0].starts_with("line 2: invalid JSON"), "{msgs:?}");
    assert!(
        msgs[1].starts_with("line 5: leftHand: expected 25 joints"),
        "{msgs:?}"
    );
    assert!(msgs[1].contains("missing wrist"), "{msgs:?}");
    assert_eq!(msgs[2], "line 6: frame: expected an object, got an array");
    assert!(
        msgs[3].starts_with("line 9: invalid JSON: invalid UTF-8"),
        "{msgs:?}"
    );
    assert!(msgs.iter().all(|m| !m.contains('\n')));
    assert_eq!(reader.lines_read(), 9);
}

#[test]
fn jsonl_reads_a_file() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let path = std::env::temp_dir().join(format!("dexbridge-track-{}.jsonl", std::process::id()));
    let frames: Vec<TrackingFrame> = (0..3).map(|i| frame(&mut rng, i + 1, i as f64)).collect();
    let text: String = frames.iter().map(|f| write_frame(f) + "\n").collect();
    std::fs::write(&path, text).expect("write temp file");
    let read: Vec<TrackingFrame> = JsonlReader::open(&path)
        .expect("opens")
        .map(|r| r.expect("reads").frame)
        .collect();
    let _ = std::fs::remove_file(&path);
    assert_eq!(read, frames);
    assert!(JsonlReader::open(path.with_extension("missing")).is_err());
}

#[test]
fn z_up_conversion_of_a_known_matrix() {
    // Head 1.6 m up (native +y), 0.5 m towards native +z, facing turned 90°
    // about native up.
    let mut head = Matrix4::identity();
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f32::consts::FRAC_PI_2);
    head.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(yaw.to_rotation_matrix().matrix());
    head[(0, 3)] = 0.2;
    head[(1, 3)] = 1.6;
    head[(2, 3)] = 0.5;
    let mut f = TrackingFrame::empty(0, 0.0);
    f.head = head;
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    f.right = Some(hand(&mut rng, 0.3, true));
    let z = f.to_z_up();

    // Translation (x, y, z) -> (x, -z, y).
    assert_eq!(z.head[(0, 3)], 0.2);
    assert_eq!(z.head[(1, 3)], -0.5);
    assert_eq!(z.head[(2, 3)], 1.6);
    // The head's own frame is unchanged: its local up (y), turned by a yaw
    // about native up, now points along world z.
    let up = z.head.fixed_view::<3, 3>(0, 0) * Vector3::y();
    assert!((up - Vector3::z()).norm() < 1e-6);
    // Exact matrix: C * head.
    let expected = Matrix4::new(
        0.0, 0.0, 1.0, 0.2, //
        1.0, 0.0, 0.0, -0.5, //
        0.0, 1.0, 0.0, 1.6, //
        0.0, 0.0, 0.0, 1.0,
    );
    assert!((z.head - expected).amax() < 1e-6, "{}", z.head);
    assert_eq!(y_up_to_z_up() * f.head, z.head);

    let (r0, r1) = (
        f.right.as_ref().expect("hand"),
        z.right.as_ref().expect("hand"),
    );
    assert_eq!(r1.wrist, y_up_to_z_up() * r0.wrist);
    assert_eq!(r1.joints, r0.joints);
    assert_eq!(r1.forearm, r0.forearm);
    // A converted frame still validates.
    assert!(FrameValidator::default().push(z).is_ok());
}

#[test]
fn joint_table_matches_the_design_order() {
    assert_eq!(JOINT_NAMES.len(), 25);
    assert_eq!(JOINT_NAMES[0], "wrist");
    assert_eq!(JOINT_NAMES[4], "thumbTip");
    assert_eq!(JOINT_NAMES[5], "indexFingerMetacarpal");
    assert_eq!(JOINT_NAMES[24], "littleFingerTip");
}

use crate::app_recording::{app_line, AppFrame, AppHand, Missing, APP_FINGER_KEYS};

/// `f` as the Tracking Streamer app records it.
fn app_frame(f: &TrackingFrame) -> AppFrame {
    let app_hand = |h: &Hand| AppHand {
        wrist: h.wrist,
        fingers: std::array::from_fn(|i| h.joints[i + 1]),
        forearm_wrist: h.forearm.map(|f| f[0]),
        forearm_arm: h.forearm.map(|f| f[1]),
    };
    AppFrame {
        timestamp: f.capture_time_s,
        system_time: 1_765_000_000.0 + f.capture_time_s,
        head: f.head,
        left: f.left.as_ref().map(app_hand),
        right: f.right.as_ref().map(app_hand),
        video_frame_index: f.seq as i64,
        video_width: 1920,
        video_height: 1080,
    }
}

#[test]
fn app_recording_lines_parse_exactly_with_the_apps_joint_names() {
    let mut rng = ChaCha8Rng::seed_from_u64(20);
    for i in 0..20u64 {
        // Even seqs have a right forearm (see `frame`).
        let mut f = frame(&mut rng, i, i as f64 / 90.0);
        if i % 3 == 0 {
            f.left = None;
        }
        let missing = if i % 2 == 0 {
            Missing::Omitted
        } else {
            Missing::Null
        };
        let line = app_line(&app_frame(&f), missing);
        assert!(line.contains("\"indexKnuckle\"") && !line.contains("Finger"));
        assert!(line.contains("\"systemTime\"") && line.contains("\"videoFrameIndex\""));
        // No `seq` in the app's lines: the caller's fallback (a line number).
        f.seq = 1000 + i;
        assert_eq!(parse_frame(&line, 1000 + i), Ok(f), "frame {i}: {line}");
    }
}

#[test]
fn app_recording_forearms_count_only_when_both_are_tracked() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let f = frame(&mut rng, 2, 1.0); // even seq: right hand with forearm
    let both = app_frame(&f);
    assert!(both.right.as_ref().is_some_and(|h| h.forearm_arm.is_some()));
    let parsed = parse_frame(&app_line(&both, Missing::Omitted), 0).expect("parses");
    assert_eq!(
        parsed.right.as_ref().and_then(|h| h.forearm),
        f.right.as_ref().and_then(|h| h.forearm)
    );

    // The app leaves out each untracked forearm joint on its own.
    let mut half = both.clone();
    if let Some(h) = half.right.as_mut() {
        h.forearm_arm = None;
    }
    let parsed = parse_frame(&app_line(&half, Missing::Omitted), 0).expect("half a forearm parses");
    assert_eq!(parsed.right.as_ref().map(|h| h.forearm), Some(None));
    assert_eq!(
        parsed.right.as_ref().map(|h| h.joints),
        f.right.as_ref().map(|h| h.joints)
    );

    // An untracked forearm joint written with a zero translation (here all
    // zero, not even a rotation) is no forearm either, and no drop.
    let mut zero = both;
    if let Some(h) = zero.right.as_mut() {
        h.forearm_wrist = Some(Matrix4::zeros());
    }
    let parsed = parse_frame(&app_line(&zero, Missing::Omitted), 0).expect("parses");
    assert_eq!(parsed.right.as_ref().map(|h| h.forearm), Some(None));
    assert!(FrameValidator::default().push(parsed).is_ok());
}

#[test]
fn app_recording_bad_hands_are_still_counted_drops() {
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let line = app_line(&app_frame(&frame(&mut rng, 1, 1.0)), Missing::Omitted);
    let edit = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut v: serde_json::Value = serde_json::from_str(&line).expect("valid JSON");
        f(&mut v);
        parse_frame(&v.to_string(), 0)
    };
    let e = edit(&|v| {
        v["rightHand"]
            .as_object_mut()
            .expect("hand")
            .remove("indexTip");
    })
    .unwrap_err();
    assert_eq!(e.kind(), DropKind::JointSet);
    assert!(e.to_string().contains("missing indexTip"), "{e}");
    let e = edit(&|v| {
        v["leftHand"]["ringKnuckle"]
            .as_array_mut()
            .expect("matrix")
            .pop();
    })
    .unwrap_err();
    assert_eq!(e.kind(), DropKind::Malformed);
    assert_eq!(
        e.to_string(),
        "leftHand.ringKnuckle: expected 16 numbers, got 15"
    );
    // The two name sets do not mix within a hand.
    let e = edit(&|v| {
        let h = v["leftHand"].as_object_mut().expect("hand");
        let m = h.remove("littleTip").expect("joint");
        h.insert("littleFingerTip".into(), m);
    })
    .unwrap_err();
    assert_eq!(e.kind(), DropKind::JointSet);
    let e = edit(&|v| {
        let h = v["leftHand"].as_object_mut().expect("hand");
        h.insert("indexSixthJoint".into(), h["wrist"].clone());
    })
    .unwrap_err();
    assert_eq!(e.to_string(), "leftHand: unknown joint \"indexSixthJoint\"");
    // The key list the generator writes is the app's: 24 finger joints.
    assert_eq!(APP_FINGER_KEYS.len(), 24);
}

#[test]
fn an_app_recording_file_replays_line_by_line() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let frames: Vec<TrackingFrame> = (0..5)
        .map(|i| frame(&mut rng, i, i as f64 / 60.0))
        .collect();
    let text: String = frames
        .iter()
        .map(|f| app_line(&app_frame(f), Missing::Omitted) + "\n")
        .collect();
    let read: Vec<_> = JsonlReader::new(text.as_bytes())
        .map(|r| r.expect("no I/O error"))
        .collect();
    assert_eq!(read.len(), 5);
    for (i, (r, f)) in read.iter().zip(&frames).enumerate() {
        assert_eq!(r.line, i + 1);
        assert_eq!(r.frame.seq, i as u64 + 1);
        assert_eq!(r.frame.right, f.right);
        assert_eq!(r.frame.left, f.left);
    }
}

#[test]
fn oversized_jsonl_lines_are_skipped_and_counted() {
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let good = |t: f64, rng: &mut ChaCha8Rng| write_frame(&frame(rng, 0, t)) + "\n";
    let (a, b) = (good(1.0, &mut rng), good(2.0, &mut rng));
    // A 64 MiB line, generated as it is read; then a line one byte over.
    let huge = std::io::repeat(b'x').take(64 << 20);
    let over = format!("\n{}\n", "x".repeat(MAX_FRAME_BYTES + 1));
    let input = std::io::BufReader::new(
        a.as_bytes()
            .chain(huge)
            .chain(over.as_bytes())
            .chain(b.as_bytes()),
    );
    let mut reader = JsonlReader::new(input);
    let lines: Vec<usize> = reader
        .by_ref()
        .map(|r| r.expect("no I/O error").line)
        .collect();
    assert_eq!(lines, vec![1, 4]);
    assert_eq!(reader.counts().oversized, 2, "{:?}", reader.counts());
    assert_eq!(reader.skipped_count(), 2);
    let msgs: Vec<String> = reader.skipped().iter().map(|s| s.to_string()).collect();
    let limit = format!("is over the {MAX_FRAME_BYTES}-byte limit");
    assert_eq!(
        msgs[0],
        format!("line 2: frame of {} bytes {limit}", (64 << 20) + 1)
    );
    assert_eq!(
        msgs[1],
        format!("line 3: frame of {} bytes {limit}", MAX_FRAME_BYTES + 1)
    );
    // Parsing itself refuses text over the limit.
    let padded = format!("{}{}", " ".repeat(MAX_FRAME_BYTES), a.trim());
    assert_eq!(
        parse_frame(&padded, 0).map_err(|e| e.kind()),
        Err(DropKind::Oversized)
    );
}

/// A frame of `frame()` moved to capture time `t`, its head nudged so it is
/// never a duplicate.
fn at(base: &TrackingFrame, t: f64) -> TrackingFrame {
    let mut f = base.clone();
    f.capture_time_s = t;
    f.head[(0, 3)] = (t as f32 * 1e-3).sin() * 0.01;
    f
}

#[test]
fn a_frame_ahead_of_the_receive_clock_is_dropped_as_future() {
    let mut rng = ChaCha8Rng::seed_from_u64(25);
    let base = frame(&mut rng, 0, 0.0);
    let mut v = FrameValidator::default();
    // The receiver's clock has another origin than the sender's.
    let recv = |t: f64| 5000.0 + t;
    for i in 0..10 {
        let t = i as f64 / 90.0;
        assert!(
            v.push_received(Ok(at(&base, t)), recv(t)).is_ok(),
            "frame {i}"
        );
    }
    // One frame stamped a day ahead (received on time) is dropped ...
    let e = v.push_received(Ok(at(&base, 86_400.0)), recv(10.0 / 90.0));
    assert_eq!(e.map_err(|r| r.kind()), Err(DropKind::Future));
    // ... and does not lock out the frames after it.
    for i in 11..20 {
        let t = i as f64 / 90.0;
        assert!(
            v.push_received(Ok(at(&base, t)), recv(t)).is_ok(),
            "frame {i}"
        );
    }
    // Network jitter is not the future: a frame that arrives late, then one
    // on time.
    let t = 20.0 / 90.0;
    assert!(v.push_received(Ok(at(&base, t)), recv(t) + 0.2).is_ok());
    assert!(v
        .push_received(Ok(at(&base, t + 1.0 / 90.0)), recv(t + 1.0 / 90.0))
        .is_ok());
    assert_eq!(v.drops().future, 1);
    assert_eq!(v.drops().total(), 1);
    assert_eq!(v.stats().accepted, 21);
}

#[test]
fn a_restarted_sender_clock_starts_a_new_time_base() {
    let mut rng = ChaCha8Rng::seed_from_u64(26);
    let base = frame(&mut rng, 0, 0.0);
    for with_receive_clock in [false, true] {
        let mut v = FrameValidator::default();
        let push = |v: &mut FrameValidator, f: TrackingFrame, recv: f64| {
            if with_receive_clock {
                v.push_received(Ok(f), recv)
            } else {
                v.push(f)
            }
        };
        for i in 0..10 {
            let t = 500.0 + i as f64 / 90.0;
            assert!(push(&mut v, at(&base, t), i as f64 / 90.0).is_ok());
        }
        // The sender restarts: its clock starts again near 0.
        let mut kinds = Vec::new();
        for i in 10..20 {
            let t = (i - 10) as f64 / 90.0;
            let r = push(&mut v, at(&base, t), i as f64 / 90.0);
            kinds.push(r.map(|_| ()).map_err(|r| r.kind()));
        }
        let ok: Vec<bool> = kinds.iter().map(|k| k.is_ok()).collect();
        assert_eq!(
            ok,
            [false, false, true, true, true, true, true, true, true, true],
            "receive clock {with_receive_clock}: {kinds:?}"
        );
        assert_eq!(kinds[0], Err(DropKind::OutOfOrder));
        let d = *v.drops();
        assert_eq!(d.time_base_reset, 2, "{d:?}");
        assert_eq!(d.out_of_order, 0, "{d:?}");
        assert_eq!(v.stats().accepted, 18);
    }
}

#[test]
fn one_accepted_far_future_frame_does_not_lock_the_stream_out() {
    let mut rng = ChaCha8Rng::seed_from_u64(27);
    let base = frame(&mut rng, 0, 0.0);
    let mut v = FrameValidator::default();
    assert!(v.push(at(&base, 1.0)).is_ok());
    // Without a receive clock nothing says it is in the future.
    assert!(v.push(at(&base, 1e9)).is_ok());
    let accepted = (2..40)
        .filter(|i| v.push(at(&base, 1.0 + *i as f64 / 90.0)).is_ok())
        .count();
    assert_eq!(accepted, 36, "{:?}", v.drops());
    assert_eq!(v.drops().time_base_reset, 2);
}

#[test]
fn a_forward_clock_step_starts_a_new_time_base_too() {
    let mut rng = ChaCha8Rng::seed_from_u64(28);
    let base = frame(&mut rng, 0, 0.0);
    let mut v = FrameValidator::default();
    for i in 0..10 {
        let t = i as f64 / 90.0;
        assert!(v.push_received(Ok(at(&base, t)), t).is_ok());
    }
    // The sender's clock steps 30 s ahead and stays there.
    let kinds: Vec<_> = (10..15)
        .map(|i| {
            let t = i as f64 / 90.0;
            v.push_received(Ok(at(&base, 30.0 + t)), t)
                .map(|_| ())
                .map_err(|r| r.kind())
        })
        .collect();
    assert_eq!(
        kinds,
        [
            Err(DropKind::Future),
            Err(DropKind::Future),
            Ok(()),
            Ok(()),
            Ok(())
        ]
    );
    assert_eq!(v.drops().time_base_reset, 2);
    assert_eq!(v.drops().future, 0);
}

#[test]
fn one_old_frame_far_behind_stays_out_of_order() {
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    let base = frame(&mut rng, 0, 0.0);
    let mut v = FrameValidator::default();
    for i in 0..30 {
        let t = 100.0 + i as f64 / 90.0;
        if i == 15 {
            assert_eq!(
                v.push(at(&base, 50.0)).map_err(|r| r.kind()),
                Err(DropKind::OutOfOrder)
            );
        }
        assert!(v.push(at(&base, t)).is_ok(), "frame {i}");
    }
    assert_eq!(v.drops().out_of_order, 1);
    assert_eq!(v.drops().time_base_reset, 0);
}

#[test]
fn a_future_stamped_frame_cannot_skip_the_wrist_jump_check() {
    let mut rng = ChaCha8Rng::seed_from_u64(30);
    let base = frame(&mut rng, 0, 0.0);
    let mut v = FrameValidator::default();
    assert!(v.push(at(&base, 1.0)).is_ok());
    let mut far = at(&base, 1e6);
    far.right.as_mut().expect("hand").wrist[(0, 3)] += 1.0;
    let e = v.push(far).unwrap_err();
    assert!(
        matches!(
            e,
            DropReason::WristJump {
                side: Side::Right,
                ..
            }
        ),
        "{e}"
    );
    // The stream goes on where it was.
    assert!(v.push(at(&base, 1.0 + 1.0 / 90.0)).is_ok());
}

#[test]
fn a_far_future_line_delays_jsonl_replay_by_at_most_the_pacing_bound() {
    use dexbridge_bridge::source::jsonl::JsonlSource;
    use dexbridge_bridge::source::{FrameSource, Poll, MAX_PACING_GAP_S};
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let base = frame(&mut rng, 0, 0.0);
    let times = [0.0, 0.011, 1e9, 0.033, 0.044];
    let text: String = times
        .iter()
        .map(|&t| write_frame(&at(&base, t)) + "\n")
        .collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("future.jsonl");
    std::fs::write(&path, text).expect("write");
    let mut src = JsonlSource::open(&path).expect("opens");
    let mut released = Vec::new();
    let mut now = 0.0;
    while now < 5.0 {
        match src.poll(now, Duration::ZERO).expect("poll") {
            Poll::Frame(inc) => released.push((now, inc.decoded.expect("decodes").capture_time_s)),
            Poll::Idle => now += 0.001,
            Poll::End => break,
        }
    }
    let got: Vec<f64> = released.iter().map(|r| r.1).collect();
    assert_eq!(got, times, "every frame is released");
    // The far-future frame waited the bound, not 1e9 s; the ones after it
    // (earlier stamps) go at once, then pacing resumes.
    let due = |i: usize| released[i].0;
    assert!(
        (due(2) - due(1) - MAX_PACING_GAP_S).abs() < 0.002,
        "{released:?}"
    );
    assert!((due(3) - due(2)).abs() < 0.002, "{released:?}");
    assert!((due(4) - due(3) - 0.011).abs() < 0.002, "{released:?}");
}

/// A file with the MCAP magic, a header record and then a record whose
/// length field claims `len` bytes.
fn crafted_mcap(opcode: u8, len: u64) -> Vec<u8> {
    let mut b = mcap::MAGIC.to_vec();
    let mut header = Vec::new();
    for s in ["", "crafted"] {
        header.extend_from_slice(&(s.len() as u32).to_le_bytes());
        header.extend_from_slice(s.as_bytes());
    }
    b.push(0x01);
    b.extend_from_slice(&(header.len() as u64).to_le_bytes());
    b.extend_from_slice(&header);
    b.push(opcode);
    b.extend_from_slice(&len.to_le_bytes());
    b.extend_from_slice(&[0u8; 64]);
    b
}

#[test]
fn a_crafted_mcap_record_length_is_a_one_line_error_not_an_abort() {
    use dexbridge_bridge::source::mcap::McapSource;
    let dir = tempfile::tempdir().expect("tempdir");
    // A message (0x05), a schema (0x03) and a channel (0x04) record each
    // claiming about 4.6e18 bytes.
    let mut outcomes = serde_json::Map::new();
    for (opcode, record) in [(0x05u8, "message"), (0x03, "schema"), (0x04, "channel")] {
        let path = dir.path().join(format!("crafted-{opcode}.mcap"));
        std::fs::write(&path, crafted_mcap(opcode, u64::MAX / 4)).expect("write");
        let e = McapSource::open(&path).err().expect("refused").to_string();
        assert_eq!(e.lines().count(), 1, "{e}");
        assert!(e.contains("exceeds limit"), "{e}");
        let file = path.display().to_string();
        outcomes.insert(
            format!("{record} record claiming 4.6e18 bytes"),
            e.replace(&file, "FILE").into(),
        );
    }
    crate::figures::report("crafted_mcap", outcomes.into());
}
