//! `dexbridge bench latency` end to end: a short idle run of both pipeline
//! configurations prints every percentile of every interval, each stage's
//! CPU share and the load average. Behaviour only: no speed is asserted.

use std::process::Command;

#[test]
fn bench_latency_json_has_every_percentile_and_the_cpu_shares() {
    let out = Command::new(env!("CARGO_BIN_EXE_dexbridge"))
        .args([
            "bench",
            "latency",
            "--seconds",
            "2",
            "--idle-only",
            "--json",
        ])
        .output()
        .expect("run dexbridge");
    assert!(
        out.status.success(),
        "bench latency failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let runs = v.as_array().expect("one object per session");
    let stages: Vec<&str> = runs.iter().filter_map(|r| r["stages"].as_str()).collect();
    assert_eq!(stages, ["processes", "threads"], "{v}");
    for r in runs {
        assert_eq!(r["condition"], "idle");
        assert!(r["steps"].as_u64() > Some(100), "{r}");
        let mut rows = vec![
            "frame_received_to_command_published",
            "hop.commands",
            "hop.steps",
            "loop.jitter",
            "unix_socket.one_way",
        ];
        let cpu: Vec<&str> = match r["stages"].as_str() {
            Some("processes") => {
                rows.push("hop.frames");
                vec!["recorder", "retarget", "sim", "source"]
            }
            _ => vec!["teleop"],
        };
        for row in rows {
            let s = &r["latency"][row];
            for p in [
                "count", "mean_us", "p50_us", "p90_us", "p99_us", "p999_us", "max_us",
            ] {
                assert!(s[p].as_f64().is_some(), "{row} lacks {p}: {r}");
            }
            assert!(s["p50_us"].as_f64() <= s["p99_us"].as_f64(), "{row}: {s}");
        }
        // The threads share one: the frames go from source to retarget directly.
        if r["stages"] == "threads" {
            assert!(r["latency"]["hop.frames"].is_null(), "{r}");
        }
        let shares = r["cpu_share"].as_object().expect("cpu shares");
        assert_eq!(shares.keys().map(String::as_str).collect::<Vec<_>>(), cpu);
        assert!(
            shares
                .values()
                .all(|s| s.as_f64().is_some_and(|s| s > 0.0 && s < 2.0)),
            "{r}"
        );
        assert!(r["load_average"].as_f64().is_some(), "{r}");
    }
}
