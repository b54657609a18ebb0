//! Tracking frame tests: JSON and binary round trips, every drop reason
//! counted, random bytes and mutated JSON never panicking, JSONL replay with
//! malformed lines, the Z-up conversion, duplicates and stale hands.

use dexbridge_bridge::tracking::binary::{self, MatrixFormat};
use dexbridge_bridge::tracking::json::{parse_frame, write_frame};
use dexbridge_bridge::tracking::jsonl::JsonlReader;
use dexbridge_bridge::tracking::{
    y_up_to_z_up, DropCounts, DropKind, DropReason, FrameError, FrameValidator, Hand, HandStatus,
    Side, TrackingFrame, ValidatorConfig, JOINT_NAMES,
};
use nalgebra::{Matrix4, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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
        let mut b = text.clone();
        for _ in 0..rng.random_range(1..6) {
            let at = rng.random_range(0..b.len());
            match rng.random_range(0..3) {
                0 => b[at] = b"0123456789.-e,:[]{}\"x "[rng.random_range(0..22)],
                1 => {
                    b.remove(at);
                }
                _ => b.insert(at, rng.random()),
            }
        }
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
