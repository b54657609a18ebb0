//! Benchmark of the datasets crate (figures for BENCHMARKS.md).
//!
//! `cargo run --release -p dexbridge-datasets --example datasets_bench -- OUT_DIR [EPISODES] [STEPS]`
//! records EPISODES synthetic episodes of STEPS steps (default 1000 × 500),
//! then times `info`, `filter` and `split` on the result, printing JSON.
use std::time::Instant;

use dexbridge_datasets::curation::{self, FilterSpec};
use dexbridge_datasets::{synthetic, Dataset, Recorder, Source};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(
        args.get(1)
            .ok_or("usage: datasets_bench OUT_DIR [EPISODES] [STEPS]")?,
    );
    let episodes: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1000);
    let steps: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(500);
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench.h5");
    if path.exists() {
        return Err(format!("{} exists", path.display()).into());
    }
    let mut rec = Recorder::create(&path, synthetic::env_args())?;
    let mut gen_s = 0.0;
    let mut append_s = 0.0;
    let mut first_10 = 0.0;
    let mut last_10 = 0.0;
    for n in 0..episodes {
        let t = Instant::now();
        let src = [Source::Teleop, Source::Synthetic, Source::Policy][(n % 3) as usize];
        let ep = synthetic::episode(n, steps, src);
        gen_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        rec.append(&ep)?;
        let dt = t.elapsed().as_secs_f64();
        append_s += dt;
        if n < 10 {
            first_10 += dt;
        }
        if n + 10 >= episodes {
            last_10 += dt;
        }
    }
    drop(rec);
    let total_steps = episodes as f64 * steps as f64;
    let time = |f: &mut dyn FnMut() -> Result<(), Box<dyn std::error::Error>>| -> Result<f64, Box<dyn std::error::Error>> {
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t = Instant::now();
            f()?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        Ok(best)
    };
    let info_s = time(&mut || {
        let ds = Dataset::open(&path)?;
        let i = curation::info(&ds)?;
        assert_eq!(i.episodes as u64, episodes);
        Ok(())
    })?;
    let filter_s = time(&mut || {
        curation::filter(
            &path,
            "good",
            &FilterSpec {
                success_only: true,
                min_len: Some(10),
                ..Default::default()
            },
        )?;
        Ok(())
    })?;
    let split_s = time(&mut || {
        curation::split(&path, 0.2, 0, None)?;
        Ok(())
    })?;
    let read_all_s = time(&mut || {
        let ds = Dataset::open(&path)?;
        let mut lo = f32::INFINITY;
        for d in ds.demos() {
            let a = ds.read_key(&d.name, "actions")?;
            lo = lo.min(a.data.iter().copied().fold(f32::INFINITY, f32::min));
        }
        assert!(lo >= -1.0);
        Ok(())
    })?;
    let size: u64 = std::fs::read_dir(dir.join("bench.h5.d"))?
        .flatten()
        .filter_map(|e| e.metadata().ok())
        .map(|m| m.len())
        .sum::<u64>()
        + std::fs::metadata(&path)?.len();
    println!(
        "{}",
        serde_json::json!({
            "episodes": episodes,
            "steps": total_steps,
            "record_append_s": append_s,
            "record_generate_s": gen_s,
            "record_steps_per_s": total_steps / append_s,
            "record_realtime_factor_at_100hz": total_steps / append_s / 100.0,
            "append_ms_first_10": first_10 * 100.0,
            "append_ms_last_10": last_10 * 100.0,
            "info_s": info_s,
            "filter_s": filter_s,
            "split_s": split_s,
            "read_all_actions_s": read_all_s,
            "bytes_on_disk": size,
            "manifest_bytes": std::fs::metadata(&path)?.len(),
        })
    );
    Ok(())
}
