//! `dexbridge bench latency`: real-time virtual-operator sessions, once on an
//! idle machine and once with a busy loop pinned to the other core, in both
//! configurations of the pipeline: four separate `dexbridge node`
//! processes (every arrow an iceoryx2 hop) and `dexbridge teleop`'s threads
//! (the source and the retargeter in one thread, no frames hop); and the
//! peer: the same-sized message copied through a Unix socket, measured in
//! the same run. Besides
//! the latency percentiles it reports each stage's share of a core (its
//! process's user and system time over the session) and the machine's load
//! average before each session.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use dexbridge::sim::TaskKind;
use dexbridge_bridge::clock::{now_ns, sleep_until_ns};
use dexbridge_bridge::latency::{text_table, LatencyHistogram, LatencySummary};
use dexbridge_bridge::shm::CommandMsg;
use serde::Serialize;
use serde_json::Value;

/// `dexbridge bench latency` arguments.
#[derive(Debug, clap::Args)]
pub struct LatencyArgs {
    /// Seconds of each session.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Task of the sessions.
    #[arg(long, value_enum, default_value = "lift")]
    pub task: TaskKind,
    /// Skip the run with the other core loaded.
    #[arg(long)]
    pub idle_only: bool,
    /// SCHED_FIFO priority for the stage loops (0 = normal scheduling).
    #[arg(long, default_value_t = 0)]
    pub rt_priority: i32,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
    /// Which configurations of the pipeline run.
    #[arg(long, value_enum, default_value = "both")]
    pub stages: StagesArg,
    /// The dexbridge binary whose `node` stages run the sessions (default:
    /// this one), to measure another build's pipeline in the same way.
    #[arg(long, value_name = "PATH")]
    pub nodes_from: Option<std::path::PathBuf>,
}

/// Which configurations of the pipeline a run measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StagesArg {
    /// Four `dexbridge node` processes.
    Processes,
    /// `dexbridge teleop`'s threads.
    Threads,
    /// Both, one after the other.
    Both,
}

impl StagesArg {
    fn configurations(self) -> &'static [Stages] {
        match self {
            StagesArg::Processes => &[Stages::Processes],
            StagesArg::Threads => &[Stages::Threads],
            StagesArg::Both => &[Stages::Processes, Stages::Threads],
        }
    }
}

/// How a session's stages run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stages {
    /// One `dexbridge node` process per stage.
    Processes,
    /// `dexbridge teleop`: threads of one process.
    Threads,
}

impl Stages {
    fn name(self) -> &'static str {
        match self {
            Stages::Processes => "processes",
            Stages::Threads => "threads",
        }
    }
}

/// The intervals the table reports, in order.
const ROWS: [&str; 8] = [
    "frame_received_to_command_published",
    "hop.frames",
    "hop.commands",
    "hop.steps",
    "command_published_to_applied",
    "end_to_end.frame_received_to_state_published",
    "loop.jitter",
    "unix_socket.one_way",
];

/// One condition's figures.
#[derive(Debug, Serialize)]
pub struct Condition {
    /// "idle" or "loaded".
    pub condition: String,
    /// How the stages ran.
    pub stages: Stages,
    /// Control steps of the session.
    pub steps: u64,
    /// Steps more than a period late.
    pub overruns: u64,
    /// The 1-minute load average before the session (`/proc/loadavg`).
    pub load_average: Option<f64>,
    /// Each stage's share of one core over the session (user + system
    /// time of its process / the session's wall time; 0.05 = 5%).
    pub cpu_share: BTreeMap<String, f64>,
    /// Percentiles by interval.
    pub latency: BTreeMap<String, LatencySummary>,
}

/// Runs `dexbridge bench latency`.
pub fn run(args: LatencyArgs) -> Result<()> {
    if !(args.seconds >= 2.0 && args.seconds.is_finite()) {
        bail!("--seconds must be at least 2 (got {})", args.seconds);
    }
    let mut results = Vec::new();
    let conditions: &[bool] = if args.idle_only {
        &[false]
    } else {
        &[false, true]
    };
    for &loaded in conditions {
        let name = if loaded { "loaded" } else { "idle" };
        let burner = loaded.then(burn_other_core).transpose()?;
        let mut runs = Vec::new();
        for &stages in args.stages.configurations() {
            eprintln!(
                "bench latency: {name} session, {}, {} s ...",
                stages.name(),
                args.seconds
            );
            runs.push(session(&args, name, stages));
        }
        let peer = unix_socket_peer(Duration::from_secs_f64(
            (args.seconds / 6.0).clamp(2.0, 10.0),
        ));
        if let Some(mut b) = burner {
            let _ = b.kill();
            let _ = b.wait();
        }
        let peer = peer?.summary();
        for r in runs {
            let mut c = r?;
            c.latency.insert("unix_socket.one_way".into(), peer);
            results.push(c);
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    print!("{}", table(&results));
    for c in &results {
        let cpu: Vec<String> = c
            .cpu_share
            .iter()
            .map(|(stage, share)| format!("{stage} {:.1}%", 100.0 * share))
            .collect();
        println!(
            "{}, {}: {} steps, {} overruns, load average {}; share of a core: {}",
            c.condition,
            c.stages.name(),
            c.steps,
            c.overruns,
            c.load_average
                .map_or_else(|| "unknown".into(), |l| format!("{l:.2}")),
            cpu.join(", ")
        );
    }
    Ok(())
}

/// The 1-minute load average, when `/proc/loadavg` can be read.
fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The table of `results`: one row per interval of [`ROWS`], one column
/// per condition (p50 / p99 / p99.9 / max, µs), as wide as its widest cell.
fn table(results: &[Condition]) -> String {
    let header: Vec<String> = std::iter::once("latency (us)".to_string())
        .chain(results.iter().map(|c| {
            format!(
                "{}, {} p50 / p99 / p99.9 / max",
                c.condition,
                c.stages.name()
            )
        }))
        .collect();
    let rows: Vec<Vec<String>> = ROWS
        .iter()
        .map(|row| {
            std::iter::once(row.to_string())
                .chain(results.iter().map(|c| match c.latency.get(*row) {
                    Some(s) => format!(
                        "{:.1} / {:.1} / {:.1} / {:.1}",
                        s.p50_us, s.p99_us, s.p999_us, s.max_us
                    ),
                    None => "-".into(),
                }))
                .collect()
        })
        .collect();
    text_table(&header, &rows)
}

/// A busy loop on CPU 1 (the "other core" of a 2-core machine).
fn burn_other_core() -> Result<Child> {
    let mut cmd = if which("taskset") {
        let mut c = Command::new("taskset");
        c.args(["-c", "1", "sh", "-c", "while :; do :; done"]);
        c
    } else {
        let mut c = Command::new("sh");
        c.args(["-c", "while :; do :; done"]);
        c
    };
    cmd.stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("starting the CPU load")
}

fn which(program: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|paths| std::env::split_paths(&paths).any(|d| d.join(program).is_file()))
}

/// One real-time session, its stages as four node processes or as
/// `teleop`'s threads; the latency histograms come from the stages that
/// measure them, the CPU shares from each process.
fn session(args: &LatencyArgs, name: &str, stages: Stages) -> Result<Condition> {
    let exe = match &args.nodes_from {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("locating the dexbridge binary")?,
    };
    let session = format!(
        "bench-latency-{name}-{}-{}",
        stages.name(),
        std::process::id()
    );
    // Episodes end on success (about 3 s for lift) or at the step limit.
    let episodes = ((args.seconds / 3.0).ceil() as usize).max(1).to_string();
    let task = args.task.name();
    let rt_priority = (args.rt_priority > 0).then(|| args.rt_priority.to_string());
    let common = [
        "--task",
        task,
        "--episodes",
        &episodes,
        "--session",
        &session,
        "--json",
    ];
    let commands: Vec<(&str, Vec<&str>)> = match stages {
        Stages::Processes => ["recorder", "retarget", "source", "sim"]
            .into_iter()
            .map(|stage| (stage, vec!["node", stage]))
            .collect(),
        Stages::Threads => vec![("teleop", vec!["teleop", "--no-view"])],
    };
    let load_average = load_average();
    let started = std::time::Instant::now();
    let mut children = Vec::new();
    for (stage, command) in commands {
        let child = Command::new(&exe)
            .args(command)
            .args(common)
            .args(
                rt_priority
                    .iter()
                    .flat_map(|p| ["--rt-priority", p.as_str()]),
            )
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the {stage} stage"))?;
        children.push((stage, child));
    }
    let mut latency = BTreeMap::new();
    let mut cpu_share = BTreeMap::new();
    let (mut steps, mut overruns) = (0, 0);
    for (stage, child) in children {
        let (status, stdout, cpu) =
            wait_with_cpu(child).with_context(|| format!("waiting for the {stage} node"))?;
        if !status.success() {
            bail!("the {stage} node failed ({status})");
        }
        cpu_share.insert(
            stage.to_string(),
            cpu.as_secs_f64() / started.elapsed().as_secs_f64(),
        );
        let v: Value =
            serde_json::from_slice(&stdout).with_context(|| format!("{stage} node output"))?;
        match stage {
            "sim" => {
                steps = v["report"]["steps"].as_u64().unwrap_or(0);
                overruns = v["report"]["overruns"].as_u64().unwrap_or(0);
            }
            "teleop" => {
                steps = v["steps"].as_u64().unwrap_or(0);
                overruns = v["overruns"].as_u64().unwrap_or(0);
            }
            _ => {}
        }
        if let Some(m) = v["latency"].as_object() {
            for (k, s) in m {
                if let Ok(s) = serde_json::from_value::<LatencySummary>(s.clone()) {
                    latency.insert(k.clone(), s);
                }
            }
        }
    }
    Ok(Condition {
        condition: name.to_string(),
        stages,
        steps,
        overruns,
        load_average,
        cpu_share,
        latency,
    })
}

/// Reads a child's standard output to its end and reaps it; returns its
/// exit status, its output and the CPU time (user + system) it used.
fn wait_with_cpu(mut child: Child) -> Result<(std::process::ExitStatus, Vec<u8>, Duration)> {
    use std::os::unix::process::ExitStatusExt;
    let mut stdout = Vec::new();
    if let Some(mut out) = child.stdout.take() {
        out.read_to_end(&mut stdout).context("reading its output")?;
    }
    let pid = libc::pid_t::try_from(child.id()).context("a process id out of range")?;
    let mut status: libc::c_int = 0;
    // SAFETY: an all-zero rusage is a valid value to be overwritten.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `pid` is our unreaped child; `status` and `usage` are valid and writable.
    let rc = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    if rc != pid {
        return Err(std::io::Error::last_os_error()).context("wait4");
    }
    let time = |t: libc::timeval| {
        Duration::from_secs(t.tv_sec as u64) + Duration::from_micros(t.tv_usec as u64)
    };
    Ok((
        std::process::ExitStatus::from_raw(status),
        stdout,
        time(usage.ru_utime) + time(usage.ru_stime),
    ))
}

/// One-way latency of a [`CommandMsg`]-sized message written into a Unix
/// socket and read by a blocked reader thread, at 500 Hz for `duration`.
fn unix_socket_peer(duration: Duration) -> Result<LatencyHistogram> {
    let size = std::mem::size_of::<CommandMsg>();
    let (mut tx, mut rx) = UnixStream::pair().context("creating a Unix socket pair")?;
    let reader = std::thread::spawn(move || -> std::io::Result<LatencyHistogram> {
        let mut h = LatencyHistogram::new();
        let mut buf = vec![0u8; size];
        loop {
            rx.read_exact(&mut buf)?;
            let now = now_ns();
            let sent = u64::from_le_bytes(buf[..8].try_into().unwrap_or([0; 8]));
            if sent == 0 {
                return Ok(h);
            }
            h.record_between(sent, now);
        }
    });
    let mut msg = vec![7u8; size];
    let period = 2_000_000u64;
    let end = now_ns() + duration.as_nanos() as u64;
    let mut next = now_ns();
    while next < end {
        sleep_until_ns(next);
        msg[..8].copy_from_slice(&now_ns().to_le_bytes());
        tx.write_all(&msg).context("writing to the Unix socket")?;
        next += period;
    }
    msg[..8].copy_from_slice(&0u64.to_le_bytes());
    tx.write_all(&msg).context("writing to the Unix socket")?;
    reader
        .join()
        .map_err(|_| anyhow::anyhow!("the Unix socket reader panicked"))?
        .context("reading from the Unix socket")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_latency_table_keeps_columns_apart_for_wide_figures() {
        let wide = LatencySummary {
            count: 10,
            mean_us: 1.0,
            p50_us: 12_345_678.9,
            p90_us: 50_000_000.0,
            p99_us: 98_765_432.1,
            p999_us: 99_999_999.9,
            max_us: 100_000_000.0,
        };
        let cond = |name: &str| Condition {
            condition: name.into(),
            stages: Stages::Processes,
            steps: 10,
            overruns: 0,
            load_average: Some(1.0),
            cpu_share: BTreeMap::new(),
            latency: [("hop.frames".to_string(), wide)].into_iter().collect(),
        };
        let t = table(&[cond("idle"), cond("loaded")]);
        let line = t
            .lines()
            .find(|l| l.starts_with("hop.frames"))
            .expect("row");
        // The two conditions' cells are separated, not run together.
        assert!(
            line.contains("100000000.0  12345678.9"),
            "columns run together: {t}"
        );
        assert_eq!(line.matches(" / ").count(), 6, "{t}");
    }
}
