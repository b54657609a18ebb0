//! `dexbridge bench sim` end to end: it runs both tasks on one and on all
//! threads and prints machine-readable figures. Behaviour only: no speed is
//! asserted (the figures belong in BENCHMARKS.md, not in CI).

use std::process::Command;

fn bench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dexbridge"))
        .args(["bench", "sim"])
        .args(args)
        .output()
        .expect("run dexbridge")
}

#[test]
fn bench_sim_json_has_positive_rates_for_both_tasks() {
    let out = bench(&[
        "--episodes",
        "1",
        "--skip-mujoco",
        "--json",
        "--vec-envs",
        "1,3",
        "--vec-steps",
        "30",
    ]);
    assert!(
        out.status.success(),
        "bench sim failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let tasks = v["tasks"].as_array().expect("tasks array");
    let names: Vec<&str> = tasks.iter().filter_map(|t| t["task"].as_str()).collect();
    assert_eq!(names, ["lift", "pick-place"]);
    for t in tasks {
        for run in ["single_thread", "all_threads"] {
            let r = &t[run];
            for key in [
                "steps_per_s",
                "steps_per_s_per_core",
                "env_step_only_steps_per_s",
            ] {
                let x = r[key].as_f64().unwrap_or(0.0);
                assert!(x > 0.0, "{} {run} {key} = {x}", t["task"]);
            }
            assert!(r["steps"].as_u64().unwrap_or(0) > 0);
            assert!(r["step_us"]["p50"].as_f64().unwrap_or(0.0) > 0.0);
            assert!(r["step_us"]["p99"].as_f64() >= r["step_us"]["p50"].as_f64());
        }
        let vec_env = t["vec_env"].as_array().expect("vec_env array");
        let sizes: Vec<u64> = vec_env.iter().filter_map(|v| v["envs"].as_u64()).collect();
        assert_eq!(sizes, [1, 3], "{} VecEnv sizes", t["task"]);
        for v in vec_env {
            // 30 steps in batches of the size: 30 and 30.
            assert_eq!(v["env_steps"], 30, "{v}");
            assert!(v["steps_per_s"].as_f64().unwrap_or(0.0) > 0.0, "{v}");
            assert!(
                v["batch_step_us"]["p50"].as_f64().unwrap_or(0.0) > 0.0,
                "{v}"
            );
        }
        assert_eq!(t["single_thread"]["threads"], 1);
        assert!(t["mujoco"].is_null(), "--skip-mujoco still ran MuJoCo");
        assert!(
            t["replay"].is_null(),
            "--skip-mujoco still replayed against MuJoCo"
        );
    }
    assert!(
        v["goal"]["measured_steps_per_s_per_core"]
            .as_f64()
            .unwrap_or(0.0)
            > 0.0
    );
    assert!(v["machine"]["nproc"].as_u64().unwrap_or(0) >= 1);
}

#[test]
fn bench_sim_skips_the_vec_env_measurement_when_asked() {
    let out = bench(&[
        "--episodes",
        "1",
        "--task",
        "lift",
        "--skip-mujoco",
        "--skip-vec-env",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    assert_eq!(v["tasks"][0]["vec_env"], serde_json::json!([]));
}

#[test]
fn bench_sim_rejects_zero_episodes_in_one_line() {
    let out = bench(&["--episodes", "0", "--skip-mujoco"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.trim().lines().count(),
        1,
        "error is not one line: {err}"
    );
    assert!(err.contains("--episodes"), "{err}");
}

#[test]
fn bench_sim_reports_a_missing_python_clearly() {
    let out = bench(&[
        "--episodes",
        "1",
        "--task",
        "lift",
        "--python",
        "/nonexistent/python-for-dexbridge",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.trim().lines().count(),
        1,
        "error is not one line: {err}"
    );
    assert!(err.contains("python-for-dexbridge"), "{err}");
}
