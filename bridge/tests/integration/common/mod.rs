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

/// `bytes` with 1 to 5 random edits: a byte replaced by one of JSON's
/// characters, removed, or a random byte inserted.
pub fn mutate(rng: &mut rand_chacha::ChaCha8Rng, mut b: Vec<u8>) -> Vec<u8> {
    use rand::Rng;
    for _ in 0..rng.random_range(1..6) {
        let at = rng.random_range(0..b.len());
        match rng.random_range(0..3) {
            0 => b[at] = b"0123456789.-e,:[]{}\"x "[rng.random_range(0..22)],
            1 => {
                b.remove(at);
            }
            _ => b.insert(at, rng.random()),
        }
    }
    b
}
