//! The Vision Pro app's stand-in server (bridge/tests/python/avp_server.py)
//! as a test fixture, shared by this crate's tests and the binary's.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};

/// A server process, killed when dropped (a failing test leaves none behind).
pub struct AvpServer(Child);

impl Drop for AvpServer {
    fn drop(&mut self) {
        self.0.kill().ok();
        self.0.wait().ok();
    }
}

/// Starts `script` with Python `py` on `port`, streaming the JSONL
/// recording `frames` (`extra`: more of its flags); returns it and its
/// stdout once it listens.
pub fn start(
    py: &Path,
    script: &Path,
    frames: &Path,
    port: u16,
    extra: &[&str],
) -> (AvpServer, BufReader<ChildStdout>) {
    let mut child = Command::new(py)
        .arg(script)
        .arg(frames)
        .arg(port.to_string())
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start avp_server.py");
    let mut out = BufReader::new(child.stdout.take().expect("stdout"));
    let mut line = String::new();
    out.read_line(&mut line).expect("the server's first line");
    assert!(line.contains("listening"), "avp_server.py said {line:?}");
    (AvpServer(child), out)
}
