//! Figures a test reports for BENCHMARKS.md's Reliability section. With
//! `DEXBRIDGE_FIGURES` set to a folder (`make reliability` sets it), a test
//! writes its figures there as `<name>.json`; otherwise nothing is written.
//! `DEXBRIDGE_FUZZ_CASES` scales the fuzz loops (each test has a small
//! default that keeps `make test` fast).
#![allow(dead_code)] // each test crate uses its own subset

/// Writes `figures` as `<name>.json` into the `DEXBRIDGE_FIGURES` folder, when set.
pub fn report(name: &str, figures: serde_json::Value) {
    let Some(dir) = std::env::var_os("DEXBRIDGE_FIGURES") else {
        return;
    };
    let path = std::path::Path::new(&dir).join(format!("{name}.json"));
    let text = serde_json::to_string_pretty(&figures).expect("figures serialise");
    std::fs::write(&path, text + "\n")
        .unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
}

/// The number of fuzz cases to run: `DEXBRIDGE_FUZZ_CASES` when set, else `default`.
pub fn cases(default: usize) -> usize {
    std::env::var("DEXBRIDGE_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
