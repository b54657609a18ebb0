//! `dexbridge bench latency`: a real-time virtual-operator session across
//! four separate `dexbridge node` processes, once on an idle machine and once
//! with a busy loop pinned to the other core, and the peer: the same-sized
//! message copied through a Unix socket, measured in the same run.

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
    /// Control steps of the session.
    pub steps: u64,
    /// Steps more than a period late.
    pub overruns: u64,
    /// Percentiles by interval.
    pub latency: std::collections::BTreeMap<String, LatencySummary>,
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
        eprintln!("bench latency: {name} session, {} s ...", args.seconds);
        let burner = loaded.then(burn_other_core).transpose()?;
        let r = session(&args, name);
        let peer = unix_socket_peer(Duration::from_secs_f64(
            (args.seconds / 6.0).clamp(2.0, 10.0),
        ));
        if let Some(mut b) = burner {
            let _ = b.kill();
            let _ = b.wait();
        }
        let mut c = r?;
        c.latency
            .insert("unix_socket.one_way".into(), peer?.summary());
        results.push(c);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    print!("{}", table(&results));
    for c in &results {
        println!(
            "{}: {} steps, {} overruns",
            c.condition, c.steps, c.overruns
        );
    }
    Ok(())
}

/// The table of `results`: one row per interval of [`ROWS`], one column
/// per condition (p50 / p99 / p99.9 / max, µs), as wide as its widest cell.
fn table(results: &[Condition]) -> String {
    let header: Vec<String> = std::iter::once("latency (us)".to_string())
        .chain(
            results
                .iter()
                .map(|c| format!("{} p50 / p99 / p99.9 / max", c.condition)),
        )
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

/// One real-time session of four node processes; their latency histograms
/// are reported per stage, so each interval comes from the stage that measures it.
fn session(args: &LatencyArgs, name: &str) -> Result<Condition> {
    let exe = std::env::current_exe().context("locating the dexbridge binary")?;
    let session = format!("bench-latency-{name}-{}", std::process::id());
    // Episodes end on success (about 3 s for lift) or at the step limit.
    let episodes = ((args.seconds / 3.0).ceil() as usize).max(1).to_string();
    let task = args.task.name();
    let mut children = Vec::new();
    for stage in ["recorder", "retarget", "source", "sim"] {
        let child = Command::new(&exe)
            .args([
                "node",
                stage,
                "--task",
                task,
                "--episodes",
                &episodes,
                "--session",
                &session,
                "--json",
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the {stage} node"))?;
        children.push((stage, child));
    }
    let mut latency = std::collections::BTreeMap::new();
    let (mut steps, mut overruns) = (0, 0);
    for (stage, child) in children {
        let out = child
            .wait_with_output()
            .with_context(|| format!("waiting for the {stage} node"))?;
        if !out.status.success() {
            bail!("the {stage} node failed ({})", out.status);
        }
        let v: Value =
            serde_json::from_slice(&out.stdout).with_context(|| format!("{stage} node output"))?;
        if stage == "sim" {
            steps = v["report"]["steps"].as_u64().unwrap_or(0);
            overruns = v["report"]["overruns"].as_u64().unwrap_or(0);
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
        steps,
        overruns,
        latency,
    })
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
            p99_us: 98_765_432.1,
            p999_us: 99_999_999.9,
            max_us: 100_000_000.0,
        };
        let cond = |name: &str| Condition {
            condition: name.into(),
            steps: 10,
            overruns: 0,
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
