//! Helpers shared by the integration tests that drive the `dexbridge` binary.
#![allow(dead_code)] // each test crate uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

#[path = "../../../bridge/tests/integration/support/figures.rs"]
pub mod figures;

/// The `dexbridge` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dexbridge"))
}

/// Runs `dexbridge ARGS`.
pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("run dexbridge")
}

/// Runs a command that must succeed; returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Runs a command that must succeed and print JSON.
pub fn json(args: &[&str]) -> serde_json::Value {
    serde_json::from_str(&ok(args)).expect("valid JSON")
}

/// Runs a command that must fail; returns its stderr, trimmed.
pub fn fails(args: &[&str]) -> String {
    let o = run(args);
    assert!(!o.status.success(), "{args:?} unexpectedly succeeded");
    String::from_utf8_lossy(&o.stderr).trim().to_string()
}

/// A failure reported by dexbridge itself: one line, `error: ...`.
pub fn fails_one_line(args: &[&str]) -> String {
    let e = fails(args);
    assert_eq!(e.lines().count(), 1, "error is not one line: {e}");
    assert!(e.starts_with("error: "), "{e}");
    e
}

/// Asserts that every named action joint's applied targets (`applied`,
/// rows of `cols` values) close as a recorded hand closes: never opening
/// beyond the first-order hold's overshoot where the closing slows (at most
/// a frame's increment, ~1e-4 rad), and ending more than 0.3 rad beyond
/// where they started.
pub fn assert_joints_close(applied: &[f32], cols: usize, names: &[&str]) {
    let n = applied.len() / cols;
    for name in names {
        let j = dexbridge_robot::joints::action_index(name).expect("joint");
        let v: Vec<f32> = (0..n).map(|i| applied[i * cols + j]).collect();
        for w in v.windows(2) {
            assert!(
                w[1] >= w[0] - 1e-3,
                "{name} went down: {} -> {}",
                w[0],
                w[1]
            );
        }
        assert!(
            v[n - 1] - v[0] > 0.3,
            "{name} rose only {} -> {}",
            v[0],
            v[n - 1]
        );
    }
}

/// Operator hand angles at closure `c` (0 open, 1 a fist): thumb and
/// fingers flex together, as the replayed closing-hand recordings do.
pub fn closing_hand_angles(c: f32) -> dexbridge_bridge::retarget::HandAngles {
    let mut a = dexbridge_bridge::retarget::HandAngles::default();
    a.thumb.cmc_flex = 0.2 + 0.6 * c;
    a.thumb.mcp = 0.5 * c;
    a.thumb.ip = 0.4 * c;
    for f in a.fingers.iter_mut() {
        f.mcp = 1.0 * c;
        f.pip = 0.9 * c;
        f.dip = 0.6 * c;
    }
    a
}

/// A TCP port on the loopback interface that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// The test venv's Python (`DEXBRIDGE_PYTHON` or build/venv/bin/python) if
/// it has `module`: skipped without it, except under `CI=true`, where it fails.
pub fn python_with(module: &str) -> Option<PathBuf> {
    python_at(
        "DEXBRIDGE_PYTHON",
        Path::new(env!("CARGO_MANIFEST_DIR")).join("build/venv/bin/python"),
        module,
    )
}

/// The Python at `$var`, else at `default`, if it imports `modules`
/// (comma-separated): skipped without it, except under `CI=true`, where it
/// fails.
pub fn python_at(var: &str, default: PathBuf, modules: &str) -> Option<PathBuf> {
    let p = std::env::var_os(var).map(PathBuf::from).unwrap_or(default);
    let works = Command::new(&p)
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if works {
        return Some(p);
    }
    let msg = format!(
        "no python with `{modules}` at {} (run `make pydeps`, which `make test` does)",
        p.display()
    );
    assert!(std::env::var("CI").as_deref() != Ok("true"), "{msg}");
    eprintln!("skipping: {msg}");
    None
}

/// Records `episodes` synthetic episodes of about `steps` steps into `path`
/// (`dataset record-synthetic`).
pub fn record_synthetic(path: &Path, episodes: usize, steps: usize) {
    ok(&[
        "dataset",
        "record-synthetic",
        path.to_str().expect("a UTF-8 path"),
        "--episodes",
        &episodes.to_string(),
        "--steps",
        &steps.to_string(),
    ]);
}

/// An in-process `--fast` lift session of the virtual operator, seed 1,
/// in a shared-memory session no other test uses.
pub fn lift_session(name: &str, episodes: usize) -> dexbridge::teleop::SessionConfig {
    let session = format!("test-{name}-{}", std::process::id());
    dexbridge::teleop::SessionConfig {
        fast: true,
        ..dexbridge::teleop::SessionConfig::virtual_operator(
            &session,
            dexbridge::sim::TaskKind::Lift,
            episodes,
            1,
        )
        .expect("the embedded retargeting map")
    }
}

/// The seed of a kill -9 test: `DEXBRIDGE_CRASH_SEED` to replay a run,
/// else a new one from the clock (the test prints it).
pub fn crash_seed() -> u64 {
    std::env::var("DEXBRIDGE_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(1)
        })
}

/// A tiny seeded generator, so that a kill -9 run can be replayed from its seed.
pub struct Lcg(pub u64);

impl Lcg {
    /// The next number below `n`.
    pub fn below(&mut self, n: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 33) % n
    }
}

/// `dexbridge node STAGE` of a lift session (seed 3) in shared-memory
/// session `session`, with `episodes` episodes and `extra` flags; stderr
/// piped, stdout piped when `report` (the stage's JSON report), else dropped.
pub fn lift_node(
    stage: &str,
    session: &str,
    episodes: usize,
    extra: &[&str],
    report: bool,
) -> Command {
    let mut c = bin();
    c.args([
        "node",
        stage,
        "--task",
        "lift",
        "--seed",
        "3",
        "--session",
        session,
    ])
    .args(["--episodes", &episodes.to_string()])
    .args(extra)
    .stdout(if report {
        std::process::Stdio::piped()
    } else {
        std::process::Stdio::null()
    })
    .stderr(std::process::Stdio::piped());
    c
}
