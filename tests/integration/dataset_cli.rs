//! `dexbridge dataset` commands end to end, including bad input.
use std::path::{Path, PathBuf};

use dexbridge_datasets::{hdf5, Dataset, Recorder};

use crate::common::{fails_one_line as fails, ok, record_synthetic};

fn record(dir: &Path, name: &str, n: u64) -> PathBuf {
    let p = dir.join(name);
    record_synthetic(&p, n as usize, 40);
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn info_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&ok(&["dataset", "info", s(p), "--json"])).unwrap()
}

#[test]
fn dataset_info_reports_summary() {
    let dir = tempfile::tempdir().unwrap();
    let p = record(dir.path(), "a.h5", 6);
    let j = info_json(&p);
    assert_eq!(j["episodes"], 6);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(j["steps"], ds.total());
    let succ = ds.demos().iter().filter(|d| d.meta.success).count() as f64 / 6.0;
    assert!((j["success_rate"].as_f64().unwrap() - succ).abs() < 1e-9);
    assert_eq!(j["length"]["min"], 40);
    assert_eq!(j["obs_keys"].as_array().unwrap().len(), 6);
    assert_eq!(j["action_min"].as_array().unwrap().len(), 21);
    for (lo, hi) in j["action_min"]
        .as_array()
        .unwrap()
        .iter()
        .zip(j["action_max"].as_array().unwrap())
    {
        let (lo, hi) = (lo.as_f64().unwrap(), hi.as_f64().unwrap());
        assert!((-1.0..=1.0).contains(&lo) && (-1.0..=1.0).contains(&hi) && lo <= hi);
    }
    let text = ok(&["dataset", "info", s(&p)]);
    assert!(text.contains("episodes: 6"), "{text}");
    assert!(text.contains("obs/hand_joint_pos (T,15)"), "{text}");
}

#[test]
fn dataset_filter_split_tag() {
    let dir = tempfile::tempdir().unwrap();
    let p = record(dir.path(), "a.h5", 10);
    let before: Vec<_> = Dataset::open(&p).unwrap().demos().to_vec();
    ok(&[
        "dataset",
        "filter",
        s(&p),
        "--name",
        "good",
        "--success",
        "--min-len",
        "45",
    ]);
    let ds = Dataset::open(&p).unwrap();
    let want: Vec<String> = before
        .iter()
        .filter(|d| d.meta.success && d.num_samples >= 45)
        .map(|d| d.name.clone())
        .collect();
    assert_eq!(ds.mask("good").unwrap(), want.as_slice());
    ok(&[
        "dataset",
        "filter",
        s(&p),
        "--name",
        "tele",
        "--source",
        "teleop",
        "--max-len",
        "80",
    ]);
    let ds = Dataset::open(&p).unwrap();
    assert!(ds
        .mask("tele")
        .unwrap()
        .iter()
        .all(|n| ds.find(n).unwrap().meta.source.as_str() == "teleop"));

    ok(&["dataset", "tag", s(&p), "--demo", "3", "--add", "bad"]);
    ok(&[
        "dataset",
        "filter",
        s(&p),
        "--name",
        "nobad",
        "--exclude-tag",
        "bad",
    ]);
    ok(&[
        "dataset",
        "filter",
        s(&p),
        "--name",
        "onlybad",
        "--tag",
        "bad",
    ]);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(ds.mask("onlybad").unwrap(), &["demo_3"]);
    assert_eq!(ds.mask("nobad").unwrap().len(), 9);
    ok(&["dataset", "tag", s(&p), "--demo", "3", "--remove", "bad"]);
    assert!(Dataset::open(&p)
        .unwrap()
        .find("demo_3")
        .unwrap()
        .meta
        .tags
        .is_empty());

    ok(&[
        "dataset",
        "split",
        s(&p),
        "--val-ratio",
        "0.3",
        "--seed",
        "5",
    ]);
    let ds = Dataset::open(&p).unwrap();
    let (tr, va) = (
        ds.mask("train").unwrap().to_vec(),
        ds.mask("valid").unwrap().to_vec(),
    );
    assert_eq!((tr.len(), va.len()), (7, 3));
    assert!(tr.iter().all(|d| !va.contains(d)));
    drop(ds);
    ok(&[
        "dataset",
        "split",
        s(&p),
        "--val-ratio",
        "0.3",
        "--seed",
        "5",
    ]);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(
        ds.mask("train").unwrap(),
        tr.as_slice(),
        "split is reproducible"
    );
    drop(ds);
    ok(&[
        "dataset",
        "split",
        s(&p),
        "--val-ratio",
        "0.5",
        "--seed",
        "1",
        "--filter-key",
        "nobad",
    ]);
    let ds = Dataset::open(&p).unwrap();
    let (a, b) = (
        ds.mask("nobad_train").unwrap(),
        ds.mask("nobad_valid").unwrap(),
    );
    assert!(a.len() + b.len() == 9 && a.iter().all(|d| !b.contains(d) && d != "demo_3"));
    // Episodes themselves were never touched.
    let after: Vec<_> = ds
        .demos()
        .iter()
        .map(|d| (d.name.clone(), d.num_samples))
        .collect();
    let orig: Vec<_> = before
        .iter()
        .map(|d| (d.name.clone(), d.num_samples))
        .collect();
    assert_eq!(after, orig);
}

#[test]
fn dataset_merge_and_pack() {
    let dir = tempfile::tempdir().unwrap();
    let a = record(dir.path(), "a.h5", 3);
    let b = record(dir.path(), "b.h5", 4);
    let out = dir.path().join("c.h5");
    ok(&["dataset", "merge", s(&a), s(&b), "--out", s(&out)]);
    let j = info_json(&out);
    assert_eq!(j["episodes"], 7);
    let (da, db) = (Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap());
    assert_eq!(j["steps"], da.total() + db.total());
    let dc = Dataset::open(&out).unwrap();
    assert_eq!(
        dc.read_episode("demo_3").unwrap(),
        db.read_episode("demo_0").unwrap()
    );
    assert_eq!(
        dc.read_episode("demo_2").unwrap(),
        da.read_episode("demo_2").unwrap()
    );
    // Refuses to overwrite.
    let e = fails(&["dataset", "merge", s(&a), s(&b), "--out", s(&out)]);
    assert!(e.contains("already exists"), "{e}");
    let packed = dir.path().join("p.h5");
    ok(&["dataset", "pack", s(&out), "--out", s(&packed)]);
    let j = info_json(&packed);
    assert_eq!(
        (j["episodes"].as_u64(), j["layout"].as_str()),
        (Some(7), Some("packed"))
    );
    ok(&["dataset", "split", s(&packed), "--val-ratio", "0.3"]);
    assert_eq!(info_json(&packed)["filter_keys"]["valid"], 2);
}

#[test]
fn dataset_bad_input_gets_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = record(dir.path(), "a.h5", 3);
    let missing = dir.path().join("missing.h5");
    for cmd in [
        vec!["dataset", "info", s(&missing)],
        vec!["dataset", "filter", s(&missing), "--name", "x"],
        vec!["dataset", "split", s(&missing)],
        vec!["dataset", "tag", s(&missing), "--demo", "0", "--add", "x"],
    ] {
        let e = fails(&cmd);
        assert!(e.contains("missing.h5: no such file"), "{e}");
    }
    assert!(!missing.exists() && !dir.path().join("missing.h5.d").exists());

    let txt = dir.path().join("notes.h5");
    std::fs::write(&txt, "just text\n").unwrap();
    assert!(fails(&["dataset", "info", s(&txt)]).contains("not an HDF5 file"));

    let bytes = std::fs::read(&good).unwrap();
    let trunc = dir.path().join("trunc.h5");
    std::fs::write(&trunc, &bytes[..bytes.len() / 3]).unwrap();
    assert!(fails(&["dataset", "info", s(&trunc)]).contains("corrupt or truncated"));

    // An older format version.
    let old = dir.path().join("old.h5");
    std::fs::copy(&good, &old).unwrap();
    {
        let f = hdf5::File::open_rw(&old).unwrap();
        f.delete_attr("dexbridge_format_version").unwrap();
        f.new_attr::<u32>()
            .create("dexbridge_format_version")
            .unwrap()
            .write_scalar(&0u32)
            .unwrap();
    }
    let e = fails(&["dataset", "info", s(&old)]);
    assert!(
        e.contains("format version 0") && e.contains("reads version 1"),
        "{e}"
    );

    // A robomimic-style file from another tool.
    let foreign = dir.path().join("foreign.h5");
    {
        let f = hdf5::File::create(&foreign).unwrap();
        f.create_group("data").unwrap();
    }
    let e = fails(&["dataset", "info", s(&foreign)]);
    assert!(e.contains("not a dexbridge dataset"), "{e}");

    let e = fails(&["dataset", "split", s(&good), "--filter-key", "nope"]);
    assert!(e.contains("no filter key mask/nope"), "{e}");
    for r in ["0", "1", "1.5", "-0.2", "nan"] {
        let e = fails(&["dataset", "split", s(&good), "--val-ratio", r]);
        assert!(e.contains("outside (0, 1)"), "{r}: {e}");
    }
    assert!(fails(&[
        "dataset",
        "filter",
        s(&good),
        "--name",
        "x",
        "--source",
        "robot"
    ])
    .contains("unknown source"));
    assert!(fails(&["dataset", "filter", s(&good), "--name", "a/b"]).contains("filter key name"));
    assert!(
        fails(&["dataset", "tag", s(&good), "--demo", "99", "--add", "x"])
            .contains("no episode demo_99")
    );

    // Incompatible merge.
    let other = dir.path().join("other.h5");
    let mut env = dexbridge_datasets::synthetic::env_args();
    env.env_kwargs.task = "pour".into();
    Recorder::create(&other, env).unwrap();
    let e = fails(&[
        "dataset",
        "merge",
        s(&good),
        s(&other),
        "--out",
        s(&dir.path().join("m.h5")),
    ]);
    assert!(
        e.contains("incompatible") && e.contains("env_kwargs.task"),
        "{e}"
    );
    assert!(!dir.path().join("m.h5").exists());
    // The good file is untouched by all of this.
    assert_eq!(info_json(&good)["episodes"], 3);
}

#[test]
fn dataset_curation_while_a_recorder_is_open_is_kept() {
    let dir = tempfile::tempdir().unwrap();
    let p = record(dir.path(), "a.h5", 3);
    let mut rec = Recorder::open(&p).unwrap();
    // Reading and curating work while a recorder has the file open ...
    assert_eq!(info_json(&p)["episodes"], 3);
    ok(&["dataset", "filter", s(&p), "--name", "x"]);
    ok(&["dataset", "tag", s(&p), "--demo", "1", "--add", "bad"]);
    // ... and the recorder's next commit keeps those edits.
    rec.append(&dexbridge_datasets::synthetic::episode(
        5,
        10,
        dexbridge_datasets::Source::Teleop,
    ))
    .unwrap();
    drop(rec);
    let j = info_json(&p);
    assert_eq!(j["episodes"], 4);
    assert_eq!(j["filter_keys"]["x"], 3);
    assert_eq!(j["tags"]["bad"], 1);
}

#[test]
fn dataset_reads_ignore_leaked_file_locks() {
    // A child forked while some process had an HDF5 file open can keep an
    // flock on it; our readers and writers do not use HDF5 file locking.
    let dir = tempfile::tempdir().unwrap();
    let p = record(dir.path(), "a.h5", 2);
    let m = std::fs::File::open(&p).unwrap();
    m.lock().unwrap();
    let e = std::fs::File::open(dir.path().join("a.h5.d/demo_0.h5")).unwrap();
    e.lock().unwrap();
    assert_eq!(info_json(&p)["obs_keys"].as_array().unwrap().len(), 6);
    ok(&["dataset", "filter", s(&p), "--name", "x"]);
    ok(&["dataset", "tag", s(&p), "--demo", "0", "--add", "t"]);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(ds.read_episode("demo_0").unwrap().len(), 40);
}
