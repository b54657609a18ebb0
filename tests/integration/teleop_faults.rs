//! A teleop session under faults: hostile messages published into its
//! shared-memory topics by another process, a stage process killed or
//! stopped mid-session, and a recorder that cannot write.

use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

use crate::common::bin;
use dexbridge_bridge::shm::{CommandFlags, CommandMsg, FrameMsg, HandMsg, ShmNode, Topic};
use dexbridge_datasets::Dataset;
use serde_json::Value;

/// A session name no other test (or run) uses.
fn session(name: &str) -> String {
    format!("test-fault-{name}-{}", std::process::id())
}

/// The hostile frames: each fails one check of the stage reading it.
fn hostile_frames() -> Vec<FrameMsg> {
    let eye: [f32; 16] = std::array::from_fn(|i| if i % 5 == 0 { 1.0 } else { 0.0 });
    let live = FrameMsg {
        capture_time_s: 1.0,
        session_time_s: 0.5,
        hand: HandMsg {
            present: 1,
            status: 1,
            wrist: eye,
            joints: [eye; 24],
            ..HandMsg::ABSENT
        },
        ..FrameMsg::EMPTY
    };
    let mut nan_time = live;
    nan_time.capture_time_s = f64::NAN;
    let mut nan_wrist = live;
    nan_wrist.hand.wrist[13] = f32::NAN;
    let mut unknown = live;
    unknown.flags = 1 << 20;
    let mut future = live;
    future.session_time_s = 1e6;
    vec![nan_time, nan_wrist, unknown, future]
}

/// The hostile commands: targets that are not numbers, and targets stamped
/// far ahead of the simulator's clock (both calibrated for episode 0).
fn hostile_commands() -> Vec<CommandMsg> {
    let calibrated = CommandMsg {
        flags: CommandFlags::CALIBRATED.bits(),
        targets: [0.3; 22],
        ..CommandMsg::EMPTY
    };
    let mut nan = calibrated;
    nan.targets[2] = f32::NAN;
    let mut future = calibrated;
    future.frame.session_time_s = 1e6;
    vec![nan, future]
}

/// In `teleop` the source and retarget stages share a thread, so the
/// simulator's commands are the shared-memory topic an intruder can reach:
/// its hostile commands are dropped and counted, and frames published on the
/// frames topic find no reader.
#[test]
fn hostile_shared_memory_messages_are_dropped_and_counted_and_the_session_goes_on() {
    let s = session("hostile");
    let node = ShmNode::new(&s, "intruder").expect("node");
    let frames = node.publisher::<FrameMsg>(Topic::Frames).expect("frames");
    let commands = node
        .publisher::<CommandMsg>(Topic::Commands)
        .expect("commands");
    let child = bin()
        .args(["teleop", "--task", "lift", "--episodes", "1", "--seed", "2"])
        .args(["--fast", "--session", &s, "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn teleop");
    let (bad_frames, bad_commands) = (hostile_frames(), hostile_commands());
    let sent = std::cell::Cell::new(0u64);
    let out = feed_until_exit(child, Duration::from_secs(120), |i| {
        sent.set(sent.get() + 2);
        frames
            .send(bad_frames[i % bad_frames.len()])
            .expect("send a frame");
        commands
            .send(bad_commands[i % bad_commands.len()])
            .expect("send a command");
    });
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let r: Value = serde_json::from_slice(&out.stdout).expect("json report");
    let rejected = &r["messages_rejected"];
    for fault in ["non_finite", "future"] {
        assert!(rejected[fault].as_u64() > Some(10), "{fault}: {r}");
    }
    // The intruder's messages changed nothing: the episode is solved.
    assert_eq!(r["successes"], 1, "{r}");
    assert!(
        stderr.contains("dropped a message on `commands`"),
        "{stderr}"
    );
    crate::common::figures::report(
        "hostile_shm",
        serde_json::json!({
            "sent": sent.get(),
            "messages_rejected": rejected,
            "solved": r["successes"] == 1,
        }),
    );
}

/// With the stages as `dexbridge node` processes the frames cross shared
/// memory too: the retarget stage drops and counts the intruder's hostile
/// frames, and the episode is still solved.
#[test]
fn hostile_frames_between_node_processes_are_dropped_and_counted() {
    let s = session("hostile-nodes");
    let node = ShmNode::new(&s, "intruder").expect("node");
    let frames = node.publisher::<FrameMsg>(Topic::Frames).expect("frames");
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("episodes.h5");
    let out_s = out.to_str().expect("path").to_string();
    let mut children = spawn_lift_stages(&s, 1, &out_s, Some("retarget"));
    let bad = hostile_frames();
    let at = children
        .iter()
        .position(|(n, _)| *n == "retarget")
        .expect("retarget");
    let (_, child) = children.remove(at);
    // The intruder publishes one frame of each hostile kind every round for
    // as long as the retarget stage runs, so each kind is counted as often
    // as the others however few rounds a loaded machine gives it.
    let retarget = feed_until_exit(child, Duration::from_secs(120), |_| {
        for frame in &bad {
            frames.send(*frame).expect("send a frame");
        }
    });
    let mut outputs = vec![("retarget", retarget)];
    for (stage, child) in children {
        outputs.push((stage, child.wait_with_output().expect("output")));
    }
    for (stage, o) in &outputs {
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{stage}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stage}: {stderr}");
    }
    let (_, retarget) = &outputs[0];
    let stderr = String::from_utf8_lossy(&retarget.stderr);
    assert!(stderr.contains("dropped a message on `frames`"), "{stderr}");
    let r: Value = serde_json::from_slice(&retarget.stdout).expect("json report");
    let rejected = &r["report"]["rejected"];
    for fault in ["non_finite", "unknown", "future"] {
        assert!(rejected[fault].as_u64() > Some(10), "{fault}: {r}");
    }
    let ds = Dataset::open(&out).expect("the dataset opens");
    assert_eq!(ds.demos().len(), 1);
    assert!(
        ds.demos()[0].meta.success,
        "the intruder's frames changed the episode"
    );
}

/// Calls `feed(i)` every 2 ms while `child` runs (at most `limit`), then
/// returns its output.
fn feed_until_exit(mut child: Child, limit: Duration, mut feed: impl FnMut(usize)) -> Output {
    let t0 = Instant::now();
    let mut i = 0;
    while child.try_wait().expect("try_wait").is_none() {
        assert!(t0.elapsed() < limit, "the session did not end");
        feed(i);
        i += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    child.wait_with_output().expect("output")
}

/// Starts a lift session of `episodes` as four `--fast` node processes
/// (recorder writing `out`, retarget, source, sim), in that order;
/// `json_stage` prints its JSON report on a piped stdout.
fn spawn_lift_stages(
    session: &str,
    episodes: usize,
    out: &str,
    json_stage: Option<&str>,
) -> Vec<(&'static str, Child)> {
    ["recorder", "retarget", "source", "sim"]
        .into_iter()
        .map(|stage| {
            let report = json_stage == Some(stage);
            let mut flags = vec!["--fast"];
            if stage == "recorder" {
                flags.extend(["--out", out]);
            }
            if report {
                flags.push("--json");
            }
            let child = crate::common::lift_node(stage, session, episodes, &flags, report)
                .spawn()
                .expect("spawn");
            (stage, child)
        })
        .collect()
}

/// How a stage leaves a running multi-process session.
#[derive(Debug, Clone, Copy)]
enum Leave {
    /// `kill -9`.
    Killed,
    /// Ctrl-C: it stops alone and leaves.
    Interrupted,
}

/// Runs a four-process session until the recorder wrote an episode, makes
/// `victim` leave as `how`, and returns the other three stages' exit
/// statuses with their stderr and how long each took to end (s).
fn session_losing(victim: &str, how: Leave) -> Vec<(String, bool, String, f64)> {
    let s = session(&format!("{victim}-{how:?}"));
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("episodes.h5");
    let out_s = out.to_str().expect("path").to_string();
    let mut children = spawn_lift_stages(&s, 50, &out_s, None);
    let t0 = Instant::now();
    // An episode is recorded, and every stage's watch (one listing per 200
    // ms) has had time to see every other stage: a `--fast` episode can end
    // within one listing period.
    while t0.elapsed() < Duration::from_secs(1)
        || Dataset::open(&out).map_or(true, |d| d.demos().is_empty())
    {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no episode recorded"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let at = children
        .iter()
        .position(|(n, _)| *n == victim)
        .expect("victim");
    let (_, mut v) = children.remove(at);
    match how {
        Leave::Killed => v.kill().expect("kill"),
        // SAFETY: signals a child process this test started.
        Leave::Interrupted => unsafe {
            libc::kill(v.id() as i32, libc::SIGINT);
        },
    }
    v.wait().expect("wait");
    let left = Instant::now();
    let mut ended = Vec::new();
    for (stage, mut child) in children {
        while child.try_wait().expect("try_wait").is_none() {
            if left.elapsed() > Duration::from_secs(20) {
                child.kill().ok();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let took = left.elapsed().as_secs_f64();
        let o = child.wait_with_output().expect("output");
        let stderr = String::from_utf8_lossy(&o.stderr).trim().to_string();
        ended.push((stage.to_string(), o.status.success(), stderr, took));
    }
    // Every episode finished before the loss is in the dataset, whole.
    let ds = Dataset::open(&out).expect("the dataset opens");
    assert!(!ds.demos().is_empty());
    for d in ds.demos() {
        assert_eq!(
            ds.read_u8(&d.name, "dones").expect("dones").last(),
            Some(&1)
        );
    }
    ended
}

#[test]
fn a_stage_process_that_dies_or_leaves_ends_the_session_within_a_second_naming_it() {
    let mut figures = serde_json::Map::new();
    for (victim, how) in [
        ("retarget", Leave::Killed),
        ("sim", Leave::Killed),
        ("recorder", Leave::Interrupted),
    ] {
        let ended = session_losing(victim, how);
        for (stage, _, stderr, took) in &ended {
            assert!(
                *took < 1.5,
                "{victim} {how:?}: {stage} took {took:.2} s to end: {stderr}"
            );
        }
        // The stage that noticed says which one is gone, in one line.
        let noticed: Vec<_> = ended.iter().filter(|(_, ok, _, _)| !ok).collect();
        assert!(!noticed.is_empty(), "{victim} {how:?}: {ended:?}");
        for (stage, _, stderr, _) in noticed {
            let last = stderr.lines().last().unwrap_or("");
            assert!(
                last.starts_with("error: ") && last.contains(victim) && last.contains("stage"),
                "{victim} {how:?}: {stage}: {stderr}"
            );
        }
        let slowest = ended.iter().map(|e| e.3).fold(0.0, f64::max);
        let first = ended
            .iter()
            .find(|e| !e.1)
            .map(|e| e.2.lines().last().unwrap_or(""));
        figures.insert(
            format!("{victim} {how:?}"),
            serde_json::json!({
                "others_ended_within_s": (slowest * 100.0).round() / 100.0,
                "error": first,
            }),
        );
    }
    crate::common::figures::report("stage_loss", figures.into());
}

/// A running `dexbridge -v teleop ARGS` whose stderr lines arrive on a
/// channel as they are printed (and all together from the reader thread).
struct Watched {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    reader: std::thread::JoinHandle<String>,
    deadline: Instant,
}

impl Watched {
    fn start(args: &[&str]) -> Watched {
        use std::io::BufRead;

        // dexbridge itself turns SIGXFSZ into write errors.
        let mut child = bin()
            .arg("-v")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn dexbridge");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, lines) = std::sync::mpsc::channel();
        let reader = std::thread::spawn(move || {
            let mut all = String::new();
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                let _ = tx.send(line.clone());
                all.push_str(&line);
                all.push('\n');
            }
            all
        });
        Watched {
            child,
            lines,
            reader,
            deadline: Instant::now() + Duration::from_secs(120),
        }
    }

    /// Waits for a stderr line containing `text`.
    fn await_line(&self, text: &str) {
        loop {
            let line = self
                .lines
                .recv_timeout(self.deadline.saturating_duration_since(Instant::now()))
                .unwrap_or_else(|e| panic!("no line with `{text}` ({e})"));
            if line.contains(text) {
                return;
            }
        }
    }

    /// Sets the process's file size limit (bytes): a "full disk" for the
    /// files it writes from now on (the shared memory the stages mapped at
    /// the start is not affected).
    fn limit_file_size(&self, bytes: libc::rlim_t) {
        let limit = libc::rlimit {
            rlim_cur: bytes,
            rlim_max: libc::RLIM_INFINITY,
        };
        // SAFETY: sets a resource limit of a child process this test started.
        let rc = unsafe {
            libc::prlimit(
                self.child.id() as libc::pid_t,
                libc::RLIMIT_FSIZE,
                &limit,
                std::ptr::null_mut(),
            )
        };
        assert_eq!(rc, 0, "prlimit: {}", std::io::Error::last_os_error());
    }

    /// Waits for the end; returns its JSON report and stderr.
    fn finish(self) -> (Value, String) {
        let o = self.child.wait_with_output().expect("output");
        let stderr = self.reader.join().expect("stderr reader");
        assert!(o.status.success(), "{stderr}");
        let r = serde_json::from_slice(&o.stdout).expect("json report");
        (r, stderr)
    }
}

#[test]
fn a_recorder_that_cannot_write_keeps_its_episodes_and_writes_them_once_it_can() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("episodes.h5");
    let out_s = out.to_str().expect("path");
    let s = session("full-disk");
    let run = Watched::start(&[
        "teleop",
        "--task",
        "lift",
        "--episodes",
        "3",
        "--seed",
        "4",
        "--fast",
        "--session",
        &s,
        "--json",
        "--out",
        out_s,
    ]);
    // Once an episode ended, no file may grow past 64 KiB (an episode file is ~250 KB).
    run.await_line("episode 0:");
    run.limit_file_size(64 << 10);
    run.await_line("kept in memory");
    // Room again: the kept episodes are written on the next retry.
    run.limit_file_size(libc::RLIM_INFINITY);
    let (r, stderr) = run.finish();
    assert!(stderr.contains("kept episodes"), "{stderr}");
    let episodes = r["per_episode"].as_array().expect("episodes");
    let demos: Vec<_> = episodes.iter().map(|e| e["demo"].as_u64()).collect();
    assert_eq!(demos, [Some(0), Some(1), Some(2)], "{r}");
    let ds = Dataset::open(&out).expect("the dataset opens");
    assert_eq!(ds.demos().len(), 3);
    for d in ds.demos() {
        assert_eq!(
            ds.read_u8(&d.name, "dones").expect("dones").last(),
            Some(&1)
        );
    }
    let kept = stderr.lines().find_map(|l| {
        let n = l.split("wrote the ").nth(1)?.split(' ').next()?;
        n.parse::<u64>().ok()
    });
    crate::common::figures::report(
        "full_disk",
        serde_json::json!({
            "episodes": 3,
            "kept_then_written": kept,
            "in_dataset": ds.demos().len(),
        }),
    );
}

#[test]
fn an_mcap_log_that_cannot_be_written_stops_and_the_session_goes_on() {
    let dir = tempfile::tempdir().expect("tmp");
    let mcap = dir.path().join("session.mcap");
    let mcap_s = mcap.to_str().expect("path");
    let s = session("full-log");
    let run = Watched::start(&[
        "teleop",
        "--task",
        "lift",
        "--episodes",
        "2",
        "--seed",
        "4",
        "--fast",
        "--session",
        &s,
        "--json",
        "--mcap",
        mcap_s,
    ]);
    run.await_line("episode 0:");
    run.limit_file_size(64 << 10);
    let (r, stderr) = run.finish();
    assert_eq!(r["successes"], 2, "{r}");
    let e = r["mcap_error"].as_str().unwrap_or_else(|| panic!("{r}"));
    assert!(e.contains("File too large"), "{e}");
    let errors: Vec<_> = stderr.lines().filter(|l| l.contains("ERROR")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(!mcap.exists());
    assert!(dir.path().join("session.mcap.partial").exists());
}
