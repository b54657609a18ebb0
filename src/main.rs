//! The `dexbridge` command line: one binary for teleop, datasets, training
//! and benchmarks. Each subcommand's wiring lives in its own `cli` module.

mod cli;

use clap::Parser;

/// Keeps freed blocks up to 32 MiB (glibc's ceiling) in the heap and trims
/// it only past 256 MiB free: by default glibc returns blocks of 128 KiB and
/// more to the kernel, so every fresh tensor of a training step page-faults
/// in newly zeroed memory (see docs/notes/bc-step-profiles.md). The
/// pipeline's own buffers are small and long-lived.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory_for_reuse() {
    // SAFETY: mallopt only sets allocator parameters; it runs before any
    // other thread exists. A refused value leaves glibc's default.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory_for_reuse() {}

/// Sets `CANDLE_NUM_THREADS=1` unless the user set it: BC computes each
/// batch in blocks side by side on the rayon pool (`grad_shards`), and
/// candle's own pool of element-wise workers, behind one lock, would
/// serialise them (see docs/notes/bc-step-profiles.md).
fn leave_candle_elementwise_to_the_caller() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // Before any other thread exists.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Rust ignores SIGPIPE, so `dexbridge dataset info X | head -1` panicked
/// printing into the closed pipe; commands that talk only to files and
/// the terminal get the Unix default back (the process ends quietly when
/// its reader goes away). Commands with peers keep ignoring it (for them a
/// closed socket is an error to handle); their one panic printing into a
/// closed standard output ends the process quietly instead, with the
/// status a shell reports for SIGPIPE (141).
#[cfg(unix)]
fn end_quietly_on_a_closed_pipe(command: &cli::Command) {
    if !command.talks_to_peers() {
        // SAFETY: sets the disposition of one signal before any other
        // thread exists.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
        return;
    }
    let closed_pipe = format!("(os error {})", libc::EPIPE);
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.starts_with("failed printing to stdout") && message.ends_with(&closed_pipe) {
            std::process::exit(128 + libc::SIGPIPE);
        }
        default_hook(info);
    }));
}

#[cfg(not(unix))]
fn end_quietly_on_a_closed_pipe(_: &cli::Command) {}

/// A file grown past the process's size limit (`ulimit -f`) is an error the
/// writer reports and the recorder retries, as a full disk is, instead of
/// SIGXFSZ killing the process with its unwritten episodes.
#[cfg(unix)]
fn report_file_size_limits_as_errors() {
    // SAFETY: sets the disposition of one signal before any other thread exists.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

#[cfg(not(unix))]
fn report_file_size_limits_as_errors() {}

/// An error and its causes joined by ": ", each on one line, leaving out a
/// cause whose text the message before it already ends with (errors that
/// print their source themselves).
fn one_line(err: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        let text = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect::<Vec<_>>()
            .join(" ");
        if !line.ends_with(&text) {
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
    }
    line
}

fn main() -> std::process::ExitCode {
    keep_freed_memory_for_reuse();
    report_file_size_limits_as_errors();
    leave_candle_elementwise_to_the_caller();
    let args = cli::Cli::parse();
    end_quietly_on_a_closed_pipe(&args.command);
    cli::init_tracing(args.verbose);
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            // One line, with its chain of causes, and a non-zero exit.
            eprintln!("error: {}", one_line(&err));
            std::process::ExitCode::FAILURE
        }
    }
}
