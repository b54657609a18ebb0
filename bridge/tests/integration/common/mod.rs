//! Helpers shared by the bridge's integration tests.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The test venv's Python (`DEXBRIDGE_PYTHON` or build/venv/bin/python) if
/// it has `module`: skipped without it, except under `CI=true`, where it fails.
pub fn python_with(module: &str) -> Option<PathBuf> {
    let p = std::env::var_os("DEXBRIDGE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../build/venv/bin/python"));
    let works = Command::new(&p)
        .args(["-c", &format!("import {module}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if works {
        return Some(p);
    }
    let msg = format!(
        "no python with `{module}` at {} (run `make pydeps`, which `make test` does)",
        p.display()
    );
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{msg}");
    }
    eprintln!("skipping: {msg}");
    None
}
