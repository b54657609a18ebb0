//! Crash safety: a recording process killed with SIGKILL at random moments,
//! many times, never loses or corrupts a completed episode; and a file being
//! recorded can be read at the same time.
use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dexbridge_datasets::{synthetic, Dataset};

const STEPS: usize = 30;
const SEED: u64 = 1000;

fn spawn_recorder(p: &Path, episodes: u64) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_dexbridge"))
        .args(["dataset", "record-synthetic"])
        .arg(p)
        .args([
            "--episodes",
            &episodes.to_string(),
            "--steps",
            &STEPS.to_string(),
        ])
        .args(["--seed", &SEED.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn recorder")
}

/// Episodes the CLI's `info --json` reports.
fn info_episodes(p: &Path) -> u64 {
    let o = Command::new(env!("CARGO_BIN_EXE_dexbridge"))
        .args(["dataset", "info", "--json"])
        .arg(p)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "info failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    j["episodes"].as_u64().unwrap()
}

#[test]
fn dataset_kill9_recorder_never_loses_completed_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("rec.h5");
    let seed = crate::common::crash_seed();
    eprintln!("crash test seed {seed} (set DEXBRIDGE_CRASH_SEED to replay)");
    let mut rng = crate::common::Lcg(seed);
    let mut confirmed = 0u64; // episodes whose commit the recorder printed
    let mut verified = 0u64; // episodes compared against the generator
    let mut kills_mid_run = 0;
    let rounds = crate::common::figures::cases(25);
    for round in 0..rounds {
        let mut child = spawn_recorder(&p, 100_000);
        // Kill anywhere from process start-up to well into recording.
        std::thread::sleep(Duration::from_micros(rng.below(250_000)));
        child.kill().expect("SIGKILL");
        let _ = child.wait();
        let mut out = String::new();
        child
            .stdout
            .take()
            .unwrap()
            .read_to_string(&mut out)
            .unwrap();
        let printed = out.lines().filter(|l| l.starts_with("committed ")).count() as u64;
        if printed > 0 {
            kills_mid_run += 1;
        }
        confirmed += printed;
        if !p.exists() {
            assert_eq!(confirmed, 0, "round {round}: file vanished");
            continue;
        }
        // The file opens, in the CLI and the library, and holds every
        // confirmed episode. Beyond those it may list episodes committed but
        // not yet printed, or adopted from an earlier crash; at most one
        // complete episode file may be unlisted (killed between the two renames).
        let n = info_episodes(&p);
        assert!(
            n >= confirmed,
            "round {round}: {n} episodes < {confirmed} confirmed"
        );
        let files = std::fs::read_dir(dir.path().join("rec.h5.d"))
            .unwrap()
            .flatten()
            .filter(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.starts_with("demo_") && name.ends_with(".h5")
            })
            .count() as u64;
        assert!(
            n <= files && files <= n + 1,
            "round {round}: {n} listed, {files} files"
        );
        let ds = Dataset::open(&p).unwrap();
        for (i, d) in ds.demos().iter().enumerate() {
            assert_eq!(d.index, i as u64, "round {round}: demos not contiguous");
        }
        while verified < n {
            let want = synthetic::numbered_episode(SEED, verified, STEPS);
            let got = ds.read_episode(&format!("demo_{verified}")).unwrap();
            assert_eq!(got, want, "round {round}: demo_{verified} differs");
            verified += 1;
        }
        confirmed = n;
    }
    assert!(
        kills_mid_run >= 5,
        "too few kills landed during recording ({kills_mid_run})"
    );
    // A last, uninterrupted run adopts any orphan and appends cleanly.
    let mut child = spawn_recorder(&p, 2);
    assert!(child.wait().unwrap().success());
    let ds = Dataset::open(&p).unwrap();
    let n = ds.demos().len() as u64;
    assert!(n >= confirmed + 2);
    for i in verified..n {
        let want = synthetic::numbered_episode(SEED, i, STEPS);
        assert_eq!(
            ds.read_episode(&format!("demo_{i}")).unwrap(),
            want,
            "demo_{i}"
        );
    }
    let side = dir.path().join("rec.h5.d");
    let stray: Vec<_> = std::fs::read_dir(&side)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(stray.is_empty(), "temporaries left behind: {stray:?}");
    crate::common::figures::report(
        "kill9_dataset_recorder",
        serde_json::json!({
            "kills": rounds,
            "kills_while_recording": kills_mid_run,
            "episodes_verified_byte_for_byte": n,
            "episodes_lost": 0,
            "temporaries_left": stray.len(),
        }),
    );
}

#[test]
fn dataset_readable_while_recording() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("live.h5");
    let mut child = spawn_recorder(&p, 60);
    let start = Instant::now();
    let mut opens = 0;
    let mut last = 0;
    while start.elapsed() < Duration::from_secs(20) {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        if !p.exists() {
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        let ds = Dataset::open(&p).expect("open while recording");
        let n = ds.demos().len();
        assert!(n >= last, "episode count went down");
        last = n;
        if let Some(d) = ds.demos().last() {
            let a = ds.read_key(&d.name, "actions").unwrap();
            assert_eq!(a.rows() as u64, d.num_samples);
        }
        opens += 1;
    }
    assert!(child.wait().unwrap().success());
    assert!(opens > 3, "only {opens} reads overlapped the recording");
    assert_eq!(Dataset::open(&p).unwrap().demos().len(), 60);
}
