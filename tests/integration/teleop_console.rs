//! The operator console of a live `dexbridge teleop` and the requests its
//! keys make: in a real terminal under tmux (send keys, read the screen;
//! skipped when tmux is not installed), and the pause and restart requests
//! on an in-process `--fast` session.

use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use dexbridge::teleop::session::run_session;
use dexbridge::teleop::SessionControl;

/// A session name no other test (or run) uses.
fn session(name: &str) -> String {
    format!("test-console-{name}-{}", std::process::id())
}

#[test]
fn a_restarted_episode_is_not_recorded_and_runs_again_on_the_same_seed() {
    let cfg = crate::common::lift_session("restart", 2);
    let control = SessionControl::default();
    // Taken on the first step of the first episode.
    control.restart_episode.store(true, Ordering::Relaxed);
    let r = run_session(&cfg, &control).expect("session");
    assert_eq!(r.restarts, 1);
    assert_eq!(r.episodes, 2, "the restarted one is not counted: {r:?}");
    let numbers: Vec<u64> = r.per_episode.iter().map(|e| e.episode).collect();
    assert_eq!(numbers, [1, 2], "a restart takes the next number");
    let seeds: Vec<u64> = r.per_episode.iter().map(|e| e.seed).collect();
    let expected: Vec<u64> = (0..2)
        .map(|i| dexbridge::expert::episode_seed(cfg.seed, i))
        .collect();
    assert_eq!(seeds, expected, "the restarted episode keeps its scene");
    assert_eq!(r.successes, 2);
    assert_eq!(
        r.calibrations, 2,
        "the abandoned episode ended before its calibration"
    );
    assert!(r.text().contains("1 episodes restarted by the operator"));
    assert_eq!(control.live.snapshot(0, Duration::ZERO).restarts, 1);
}

#[test]
fn a_paused_session_holds_the_robot_on_every_step() {
    let cfg = crate::common::lift_session("pause", 1);
    let control = SessionControl::default();
    control.pause.store(true, Ordering::Relaxed);
    let r = run_session(&cfg, &control).expect("session");
    assert!(r.steps > 0);
    assert_eq!(r.hold_steps, r.steps, "{r:?}");
    assert_eq!(r.successes, 0);
    let live = control.live.snapshot(0, Duration::ZERO);
    assert_eq!(live.hold_steps, r.steps);
    assert_eq!(live.finished, 1);
}

fn tmux(sock: &str, args: &[&str]) -> String {
    let o = Command::new("tmux")
        .arg("-S")
        .arg(sock)
        .args(args)
        .stderr(std::process::Stdio::null())
        .output()
        .expect("tmux");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The number after `label` on the screen (`held 52 steps` for `held `).
fn number_after(screen: &str, label: &str) -> Option<f64> {
    let rest = &screen[screen.find(label)? + label.len()..];
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(rest.len());
    rest[..end].parse().ok()
}

#[test]
fn the_operator_console_shows_the_session_and_its_keys_steer_it() {
    if Command::new("tmux").arg("-V").output().is_err() {
        eprintln!("skipping: tmux not installed");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let sock = dir.path().join("tmux.sock");
    let sock = sock.to_str().expect("utf-8 path");
    let name = session("tmux");
    let cmd = format!(
        "{} teleop --task lift --episodes 30 --session {name}; echo \"exit status $?\"; sleep 30",
        env!("CARGO_BIN_EXE_dexbridge")
    );
    let t = |args: &[&str]| tmux(sock, args);
    t(&[
        "new-session",
        "-d",
        "-s",
        &name,
        "-x",
        "100",
        "-y",
        "40",
        "sh",
        "-c",
        &cmd,
    ]);
    let screen = || t(&["capture-pane", "-p", "-t", &name]);
    let wait = |what: &str, ok: &dyn Fn(&str) -> bool| {
        let start = Instant::now();
        loop {
            let s = screen();
            if ok(&s) {
                return s;
            }
            if start.elapsed() > Duration::from_secs(15) {
                t(&["kill-server"]);
                panic!("timed out waiting for {what}; screen:\n{s}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    let keys = |k: &str| {
        t(&["send-keys", "-t", &name, k]);
    };

    // Every field, and they move.
    let first = wait("the robot following", &|s| s.contains("following"));
    for field in [
        "lift via virtual-operator",
        "episode",
        "/30   step",
        "elapsed",
        "successes",
        "tracking",
        "drops 0",
        "safety",
        "wrist",
        "calibrations 1",
        "loop jitter     p99 ",
        "frame->command  p99 ",
        "q end session",
    ] {
        assert!(first.contains(field), "no {field:?} in\n{first}");
    }
    let hz = number_after(&first, "tracking        ").expect("a tracking rate");
    assert!(hz > 10.0, "tracking at {hz} Hz:\n{first}");
    let elapsed = |s: &str| number_after(s, "elapsed         0:");
    let e0 = elapsed(&first).expect("elapsed");
    wait("the clock to move", &|s| elapsed(s).is_some_and(|e| e > e0));

    // Space: the robot holds and its hold steps grow; space again resumes.
    keys("Space");
    let paused = wait("the pause", &|s| s.contains("held (paused)"));
    let held = |s: &str| number_after(s, "held (paused)   held ");
    let h0 = held(&paused).expect("hold steps");
    wait("hold steps to grow", &|s| {
        held(s).is_some_and(|h| h >= h0 + 20.0)
    });
    keys("Space");
    wait("the resume", &|s| s.contains("resumed"));

    // r: the episode starts again.
    keys("r");
    wait("the restart", &|s| s.contains("restarts 1"));

    // c: a re-calibration is taken (once the new episode is calibrated).
    keys("c");
    wait("the re-calibration", &|s| s.contains("re-calibrations 1"));

    // q: the session ends cleanly with its summary.
    keys("q");
    let end = wait("the end", &|s| s.contains("exit status"));
    t(&["kill-server"]);
    assert!(end.contains("exit status 0"), "{end}");
    assert!(end.contains("episodes solved"), "{end}");
    assert!(end.contains("ended early: interrupted"), "{end}");
    assert!(
        end.contains("1 episodes restarted by the operator"),
        "{end}"
    );
}
