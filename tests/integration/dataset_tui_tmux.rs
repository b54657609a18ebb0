//! The TUI in a real terminal: run under tmux, send keys, read the screen.
//! Skipped when tmux is not installed.
use std::process::Command;
use std::time::{Duration, Instant};

fn tmux(args: &[&str]) -> String {
    let o = Command::new("tmux")
        .args(args)
        .stderr(std::process::Stdio::null())
        .output()
        .expect("tmux");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn dataset_tui_in_tmux() {
    if Command::new("tmux").arg("-V").output().is_err() {
        eprintln!("skipping: tmux not installed");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.h5");
    let bin = env!("CARGO_BIN_EXE_dexbridge");
    let o = Command::new(bin)
        .args(["dataset", "record-synthetic"])
        .arg(&p)
        .args(["--episodes", "8", "--steps", "30"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let session = format!("dexbridge-tui-{}", std::process::id());
    let sock = dir.path().join("tmux.sock");
    let sock = sock.to_str().unwrap();
    let cmd = format!("{bin} dataset tui {}", p.display());
    let t = |args: &[&str]| {
        let mut v = vec!["-S", sock];
        v.extend_from_slice(args);
        tmux(&v)
    };
    t(&[
        "new-session",
        "-d",
        "-s",
        &session,
        "-x",
        "200",
        "-y",
        "45",
        &cmd,
    ]);
    let wait = |needle: &str| {
        let start = Instant::now();
        loop {
            let screen = t(&["capture-pane", "-p", "-t", &session]);
            if screen.contains(needle) {
                return screen;
            }
            if start.elapsed() > Duration::from_secs(10) {
                t(&["kill-server"]);
                panic!("timed out waiting for {needle:?}; screen:\n{screen}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let screen = wait("8 of 8 episodes");
    assert!(
        screen.contains("demo") && screen.contains("q quit"),
        "{screen}"
    );
    // Mark demo_1 excluded, write a filter key, then quit.
    t(&["send-keys", "-t", &session, "j", "x"]);
    wait("demo_1 excluded");
    t(&[
        "send-keys",
        "-t",
        &session,
        "w",
        "k",
        "e",
        "p",
        "t",
        "Enter",
    ]);
    wait("wrote mask/kept (7 episodes)");
    // A recording appends while the TUI is open: it refreshes.
    let o = Command::new(bin)
        .args(["dataset", "record-synthetic"])
        .arg(&p)
        .args(["--episodes", "2", "--steps", "30"])
        .output()
        .unwrap();
    assert!(o.status.success());
    wait("10 of 10 episodes");
    t(&["send-keys", "-t", &session, "q"]);
    let start = Instant::now();
    while Command::new("tmux")
        .args(["-S", sock, "has-session", "-t", &session])
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
    {
        assert!(start.elapsed() < Duration::from_secs(5), "TUI did not quit");
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = t(&["kill-server"]);
}
