//! Library-level tests: record, read back, curate, reject bad files.
use dexbridge_datasets::curation::{self, FilterSpec};
use dexbridge_datasets::{synthetic, Dataset, DatasetError, Recorder, Source};

fn record(path: &std::path::Path, n: u64) -> Vec<dexbridge_datasets::Episode> {
    let mut r = Recorder::create(path, synthetic::env_args()).unwrap();
    let mut eps = Vec::new();
    for i in 0..n {
        let src = if i % 2 == 0 {
            Source::Teleop
        } else {
            Source::Synthetic
        };
        let ep = synthetic::episode(i, 20 + i as usize * 5, src);
        assert_eq!(r.append(&ep).unwrap(), i);
        eps.push(ep);
    }
    eps
}

#[test]
fn roundtrip_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.h5");
    let eps = record(&p, 4);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(ds.demos().len(), 4);
    assert_eq!(ds.total(), eps.iter().map(|e| e.len() as u64).sum::<u64>());
    for (i, ep) in eps.iter().enumerate() {
        let name = format!("demo_{i}");
        let back = ds.read_episode(&name).unwrap();
        assert_eq!(&back, ep, "episode {i}");
        let a = ds.read_key(&name, "actions").unwrap();
        assert!(a.data.iter().all(|v| (-1.0..=1.0).contains(v)));
    }
    let obs = ds.obs_keys().unwrap();
    assert_eq!(obs.len(), 6);
    assert!(matches!(
        ds.read_key("demo_0", "nope"),
        Err(DatasetError::UnknownKey { .. })
    ));
    assert!(matches!(
        ds.mask("x"),
        Err(DatasetError::UnknownMask { .. })
    ));
}

#[test]
fn reopen_appends_and_recovers_orphans() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.h5");
    record(&p, 2);
    // Simulate a crash after the episode file landed but before the manifest.
    let side = dir.path().join("d.h5.d");
    std::fs::copy(side.join("demo_1.h5"), side.join("demo_2.h5")).unwrap();
    std::fs::write(side.join(".demo_3.h5.tmp-999"), b"garbage").unwrap();
    assert_eq!(Dataset::open(&p).unwrap().demos().len(), 2);
    let mut r = Recorder::open(&p).unwrap();
    assert_eq!(r.len(), 3);
    assert_eq!(
        r.append(&synthetic::episode(9, 10, Source::Policy))
            .unwrap(),
        3
    );
    drop(r);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(ds.demos().len(), 4);
    assert!(!side.join(".demo_3.h5.tmp-999").exists());
}

#[test]
fn curation_filter_split_tag_merge_pack() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.h5");
    record(&p, 6);
    let sel = curation::filter(
        &p,
        "teleop",
        &FilterSpec {
            source: Some(Source::Teleop),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(sel, vec!["demo_0", "demo_2", "demo_4"]);
    let s1 = curation::split(&p, 0.5, 7, None).unwrap();
    let s2 = curation::choose_split(
        &(0..6).map(|i| format!("demo_{i}")).collect::<Vec<_>>(),
        0.5,
        7,
    )
    .unwrap();
    assert_eq!((s1.train.clone(), s1.valid.clone()), s2);
    assert_eq!(s1.train.len() + s1.valid.len(), 6);
    assert!(s1.train.iter().all(|d| !s1.valid.contains(d)));
    assert!(curation::split(&p, 1.0, 0, None).is_err());
    assert!(matches!(
        curation::split(&p, 0.2, 0, Some("nope")),
        Err(DatasetError::UnknownMask { .. })
    ));
    let tags = curation::tag(&p, 3, &["bad".into()], &[]).unwrap();
    assert_eq!(tags, vec!["bad"]);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(ds.find("demo_3").unwrap().meta.tags, vec!["bad"]);
    let a = ds.hdf5().group("data/demo_3").unwrap();
    let t: dexbridge_datasets::hdf5::types::VarLenUnicode =
        a.attr("tags").unwrap().read_scalar().unwrap();
    assert_eq!(t.as_str(), "[\"bad\"]");
    drop(a);
    drop(ds);
    let ex = curation::filter(
        &p,
        "good",
        &FilterSpec {
            exclude_tag: Some("bad".into()),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(ex.len(), 5);

    let q = dir.path().join("e.h5");
    record(&q, 2);
    let out = dir.path().join("m.h5");
    let rep = curation::merge(&[p.clone(), q.clone()], &out).unwrap();
    assert_eq!(rep.episodes, 8);
    let m = Dataset::open(&out).unwrap();
    assert_eq!(m.demos().len(), 8);
    assert_eq!(m.find("demo_3").unwrap().meta.tags, vec!["bad"]);
    assert_eq!(m.mask("teleop").unwrap(), &["demo_0", "demo_2", "demo_4"]);
    let orig = Dataset::open(&q).unwrap().read_episode("demo_1").unwrap();
    assert_eq!(m.read_episode("demo_7").unwrap(), orig);

    // Incompatible env args.
    let r = dir.path().join("r.h5");
    let mut env = synthetic::env_args();
    env.env_kwargs.control_rate_hz = 50.0;
    Recorder::create(&r, env).unwrap();
    let err = curation::merge(&[p.clone(), r.clone()], &dir.path().join("x.h5")).unwrap_err();
    assert!(err.to_string().contains("control_rate_hz"), "{err}");

    // Pack, then edit the packed file.
    let packed = dir.path().join("packed.h5");
    curation::pack(&out, &packed).unwrap();
    let pk = Dataset::open(&packed).unwrap();
    assert_eq!(pk.read_episode("demo_7").unwrap(), orig);
    drop(pk);
    curation::split(&packed, 0.25, 1, None).unwrap();
    curation::tag(&packed, 0, &["x".into()], &[]).unwrap();
    let pk = Dataset::open(&packed).unwrap();
    assert_eq!(pk.mask("train").unwrap().len(), 6);
    assert_eq!(pk.find("demo_0").unwrap().meta.tags, vec!["x"]);
}

#[test]
fn bad_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.h5");
    let e = Dataset::open(&missing).err().unwrap();
    assert!(matches!(e, DatasetError::NotFound { .. }), "{e}");
    let txt = dir.path().join("a.h5");
    std::fs::write(&txt, b"hello world, not hdf5").unwrap();
    let e = Dataset::open(&txt).err().unwrap();
    assert!(e.to_string().contains("not an HDF5 file"), "{e}");
    let p = dir.path().join("d.h5");
    record(&p, 1);
    let bytes = std::fs::read(&p).unwrap();
    let tr = dir.path().join("t.h5");
    std::fs::write(&tr, &bytes[..bytes.len() / 2]).unwrap();
    let e = Dataset::open(&tr).err().unwrap();
    assert!(matches!(e, DatasetError::Corrupt { .. }), "{e}");
    assert!(!e.to_string().contains('\n'));
    let e = Dataset::open(p.with_extension("h5.d").join("demo_0.h5"))
        .err()
        .unwrap();
    assert!(matches!(e, DatasetError::Foreign { .. }), "{e}");
}

#[test]
fn episode_buffer_collects_steps() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b.h5");
    let src = synthetic::episode(3, 12, Source::Teleop);
    let mut buf = dexbridge_datasets::EpisodeBuffer::new();
    for t in 0..src.len() {
        let obs: Vec<(&str, &[f32])> = src
            .obs
            .iter()
            .map(|(k, m)| (k.as_str(), m.row(t)))
            .collect();
        let next: Vec<(&str, &[f32])> = src
            .next_obs
            .iter()
            .map(|(k, m)| (k.as_str(), m.row(t)))
            .collect();
        buf.push(
            src.actions_raw.row(t),
            src.rewards[t],
            src.dones[t] != 0,
            src.states.row(t),
            &obs,
            &next,
            src.tracking.as_ref().map(|m| m.row(t)),
            &[("tracking_stale", src.flags["tracking_stale"][t])],
        );
    }
    assert_eq!(buf.len(), 12);
    let ep = buf.finish(src.meta.clone().unwrap());
    assert_eq!(ep, src);
    assert!(buf.is_empty());
    let mut r = Recorder::create(&p, synthetic::env_args()).unwrap();
    r.append(&ep).unwrap();
    assert_eq!(
        Dataset::open(&p).unwrap().read_episode("demo_0").unwrap(),
        src
    );
    // Invalid episodes are refused before anything is written.
    let mut bad = src.clone();
    bad.rewards.pop();
    assert!(matches!(r.append(&bad), Err(DatasetError::Invalid(_))));
    assert_eq!(Dataset::open(&p).unwrap().demos().len(), 1);
}
