//! `dexbridge dataset export/import --format lerobot`: an expert recording
//! exported and loaded by the real `lerobot` package
//! (tests/python/check_lerobot.py), export → import giving the same dataset,
//! and one-line errors on bad input. The lerobot Python comes from
//! `DEXBRIDGE_LEROBOT_PYTHON` or the cached venv `make pydeps` installs at
//! `~/.cache/dexbridge/lerobot-0.4.4`; without it the Python check is
//! skipped, except under `CI=true`, where it fails.
use std::path::{Path, PathBuf};
use std::process::Command;

use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::demos::write_expert_dataset;
use dexbridge_datasets::Dataset;

use crate::common::{fails_one_line as fails, ok, python_at, record_synthetic};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `dataset VERB SRC --format lerobot --out OUT EXTRA...` (VERB export or import).
fn lerobot<'a>(verb: &'a str, src: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "dataset",
        verb,
        s(src),
        "--format",
        "lerobot",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    args
}

/// The Python with `lerobot` and `h5py` (`DEXBRIDGE_LEROBOT_PYTHON` or the
/// cached venv), if installed.
fn lerobot_python() -> Option<PathBuf> {
    let home = std::env::var_os("HOME").unwrap_or_default();
    python_at(
        "DEXBRIDGE_LEROBOT_PYTHON",
        Path::new(&home).join(".cache/dexbridge/lerobot-0.4.4/bin/python"),
        "lerobot.datasets.lerobot_dataset, h5py",
    )
}

/// Episodes as compared across a round trip: what LeRobot's layout carries.
fn episodes(p: &Path) -> Vec<dexbridge_datasets::Episode> {
    let ds = Dataset::open(p).unwrap();
    ds.demos()
        .iter()
        .map(|d| {
            let mut e = ds.read_episode(&d.name).unwrap();
            e.tracking = None;
            e.flags.clear();
            e
        })
        .collect()
}

#[test]
fn lerobot_export_of_a_recording_loads_in_lerobot_and_trains_back() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.h5");
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 60;
    // 3 expert episodes with a train/valid split (mask/train, mask/valid).
    write_expert_dataset(&data, &spec, 3, 1, 0.34).unwrap();
    let out = dir.path().join("lerobot");
    let text = ok(&lerobot(
        "export",
        &data,
        &out,
        &["--task-text", "Lift the cube"],
    ));
    assert!(text.contains("3 episodes"), "{text}");
    let ds = Dataset::open(&data).unwrap();
    let n_valid = ds.mask("valid").unwrap().len();
    assert!(n_valid > 0);
    if let Some(py) = lerobot_python() {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_lerobot.py");
        let o = Command::new(py)
            .arg(script)
            .arg(&out)
            .arg(&data)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "lerobot check failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(j["episodes"], 3);
        assert_eq!(j["frames"], ds.total());
        assert_eq!(j["task"], "Lift the cube");
        assert_eq!(j["fps"], ds.env_args().env_kwargs.control_rate_hz as u64);
        let a = 3 - n_valid;
        assert_eq!(j["splits"]["train"], format!("0:{a}"));
        assert_eq!(j["splits"]["valid"], format!("{a}:3"));
    }

    // Back to HDF5: the curation commands and BC training accept it.
    let back = dir.path().join("back.h5");
    ok(&lerobot("import", &out, &back, &[]));
    let b = Dataset::open(&back).unwrap();
    assert_eq!(b.total(), ds.total());
    assert_eq!(b.env_args(), ds.env_args());
    assert_eq!(b.mask("valid").unwrap().len(), n_valid);
    ok(&["dataset", "info", s(&back)]);
    ok(&[
        "dataset",
        "filter",
        s(&back),
        "--name",
        "long",
        "--min-len",
        "2",
    ]);
    ok(&[
        "dataset",
        "split",
        s(&back),
        "--filter-key",
        "long",
        "--val-ratio",
        "0.34",
    ]);
    let cfg = dir.path().join("small.toml");
    std::fs::write(
        &cfg,
        "hidden = [16]\nepochs = 1\nbatch_size = 64\neval_every = 1\neval_episodes = 1\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    ok(&[
        "train",
        "bc",
        "--task",
        "lift",
        "--dataset",
        s(&back),
        "--out",
        s(&run),
        "--config",
        s(&cfg),
    ]);
}

#[test]
fn lerobot_export_then_import_is_the_same_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.h5");
    record_synthetic(&a, 7, 15);
    ok(&["dataset", "filter", s(&a), "--name", "good", "--success"]);
    ok(&["dataset", "tag", s(&a), "--demo", "2", "--add", "bad"]);
    let out = dir.path().join("lr");
    let text = ok(&lerobot("export", &a, &out, &[]));
    assert!(
        text.contains("not exported (no LeRobot feature): tracking, tracking_stale"),
        "{text}"
    );
    let b = dir.path().join("b.h5");
    ok(&lerobot("import", &out, &b, &[]));
    let (da, db) = (Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap());
    assert_eq!(da.env_args(), db.env_args());
    assert_eq!(da.masks(), db.masks());
    assert_eq!(da.demos(), db.demos());
    assert_eq!(episodes(&a), episodes(&b));

    // --filter-key exports only that key's episodes.
    let good = da.mask("good").unwrap().to_vec();
    let out2 = dir.path().join("good");
    ok(&lerobot("export", &a, &out2, &["--filter-key", "good"]));
    let c = dir.path().join("c.h5");
    ok(&lerobot("import", &out2, &c, &[]));
    let dc = Dataset::open(&c).unwrap();
    assert_eq!(dc.demos().len(), good.len());
    assert_eq!(dc.mask("good").unwrap().len(), good.len());
    assert!(dc.demos().iter().all(|d| d.meta.success));
}

#[test]
fn lerobot_bad_input_gives_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.h5");
    record_synthetic(&a, 2, 10);
    let out = dir.path().join("lr");
    let e = fails(&lerobot("export", &a, &out, &["--filter-key", "nope"]));
    assert!(e.contains("no filter key mask/nope"), "{e}");
    assert!(!out.join("meta/info.json").exists());
    ok(&lerobot("export", &a, &out, &[]));
    let e = fails(&lerobot("export", &a, &out, &[]));
    assert!(e.contains("already exists"), "{e}");
    let e = fails(&lerobot("import", &out, &a, &[]));
    assert!(e.contains("already exists"), "{e}");

    // A v2.1 dataset: told to convert it.
    let v21 = dir.path().join("v21");
    std::fs::create_dir_all(v21.join("meta")).unwrap();
    std::fs::write(
        v21.join("meta/info.json"),
        r#"{"codebase_version": "v2.1", "fps": 30, "features": {}}"#,
    )
    .unwrap();
    let b = dir.path().join("b.h5");
    let e = fails(&lerobot("import", &v21, &b, &[]));
    assert!(e.contains("v2.1") && e.contains("convert"), "{e}");

    // Data files that do not match meta/episodes: nothing is left behind.
    let data_file = out.join("data/chunk-000/file-000.parquet");
    let saved = std::fs::read(&data_file).unwrap();
    std::fs::remove_file(&data_file).unwrap();
    let e = fails(&lerobot("import", &out, &b, &[]));
    assert!(e.contains("the data files hold 0 episodes"), "{e}");
    assert!(!b.exists() && !dir.path().join("b.h5.d").exists());
    std::fs::write(&data_file, saved).unwrap();

    // A dataset with a camera: the error names the video feature.
    let info_path = out.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]["observation.images.top"] = serde_json::json!({"dtype": "video", "shape": [480, 640, 3], "names": ["height", "width", "channels"]});
    std::fs::write(&info_path, info.to_string()).unwrap();
    let e = fails(&lerobot("import", &out, &b, &[]));
    assert!(e.contains("observation.images.top (video)"), "{e}");

    // No info.json (e.g. an interrupted export).
    let e = fails(&lerobot("import", dir.path(), &b, &[]));
    assert!(e.contains("no meta/info.json"), "{e}");
    assert!(!b.exists());
}

#[test]
fn lerobot_import_of_a_dataset_lerobot_wrote() {
    let Some(py) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let foreign = dir.path().join("foreign");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_lerobot.py");
    let o = Command::new(py)
        .arg(script)
        .arg("make")
        .arg(&foreign)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let h5 = dir.path().join("f.h5");
    ok(&lerobot("import", &foreign, &h5, &[]));
    let ds = Dataset::open(&h5).unwrap();
    let kw = &ds.env_args().env_kwargs;
    assert_eq!(
        (kw.task.as_str(), kw.robot.as_str()),
        ("pick the cube", "so100")
    );
    assert_eq!(kw.control_rate_hz, 30.0);
    assert_eq!(kw.action_layout.names, ["j0", "j1", "j2"]);
    assert_eq!(ds.mask("train").unwrap().len(), 3);
    let lens: Vec<u64> = ds.demos().iter().map(|d| d.num_samples).collect();
    assert_eq!(lens, [5, 7, 6]);
    for (e, d) in ds.demos().iter().enumerate() {
        let ep = ds.read_episode(&d.name).unwrap();
        let n = lens[e] as usize;
        let e = e as f32;
        for t in 0..n {
            let tf = t as f32;
            assert_eq!(ep.obs["state"].row(t), [e, tf, e * tf, 0.5]);
            // Python computes in f64, then stores f32.
            let (a0, r) = ((0.1 * t as f64) as f32, (t as f64 / 10.0) as f32);
            assert_eq!(ep.actions_raw.row(t), [a0, -e, tf + e]);
            assert_eq!(ep.rewards[t], r);
            assert_eq!(ep.dones[t], u8::from(t == n - 1));
        }
        // Next observations: the following frame's, the last one repeated.
        assert_eq!(ep.next_obs["state"].row(0), ep.obs["state"].row(1));
        assert_eq!(ep.next_obs["state"].row(n - 1), ep.obs["state"].row(n - 1));
    }
}
