//! Checkpoints from hostile or damaged files and crashed saves: a corpus of
//! sidecars and weights files, each corrupted in one field from a real
//! checkpoint, gives one-line errors naming the file and the field on every
//! load path and never panics; every state a crash can leave a save in
//! loads as the old or the new checkpoint; and a real `dexbridge train bc`
//! killed with SIGKILL at random moments leaves only checkpoints that load
//! and a run that resumes.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use candle_core::Device;
use dexbridge::sim::{TaskKind, TaskSpec};
use dexbridge::train::action::{ActionNorm, ActionSpec};
use dexbridge::train::checkpoint::{self, CheckpointMeta};
use dexbridge::train::demos::write_expert_dataset;
use dexbridge::train::model::{ActorCritic, Arch};
use dexbridge::train::nn::{Activation, ObsNorm};
use dexbridge::train::optim::AdamW;
use dexbridge::train::policy::Policy;
use serde_json::{json, Value};

fn arch() -> Arch {
    Arch {
        obs_dim: 4,
        act_dim: 2,
        actor_hidden: vec![8],
        critic_hidden: vec![],
        activation: Activation::Relu,
        init_std: 0.5,
        value_heads: 1,
    }
}

fn meta(arch: Arch, completed: usize) -> CheckpointMeta {
    let mut obs_norm = ObsNorm::new(arch.obs_dim, true);
    obs_norm.update(&[0.0, 1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0]);
    CheckpointMeta {
        algorithm: "bc-mse".into(),
        code_version: "test".into(),
        created_unix: 0,
        task: "toy".into(),
        obs_keys: vec![],
        action: ActionSpec {
            names: vec!["a".into(), "b".into()],
            lower: vec![-1.0; 2],
            upper: vec![1.0; 2],
            arm: Default::default(),
        },
        obs_norm,
        arch,
        dataset: None,
        hyper_parameters: Value::Null,
        seed: 0,
        progress: checkpoint::TrainProgress {
            completed,
            ..Default::default()
        },
        action_norm: Some(ActionNorm {
            mean: vec![0.0, 0.1],
            std: vec![1.0, 0.5],
        }),
        chunk: 1,
        sim_revision: None,
    }
}

/// A real checkpoint `ck` (weights, optimiser, sidecar) in `dir`, the
/// weights drawn with `seed`.
fn real(dir: &Path, seed: u64, completed: usize) -> ActorCritic {
    let model = ActorCritic::new(&arch(), seed, &Device::Cpu).unwrap();
    let opt = AdamW::new(model.store.vars(), 1e-3, 0.0).unwrap();
    checkpoint::save(dir, "ck", &model, &meta(arch(), completed), Some(&opt)).unwrap();
    model
}

fn sidecar(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("ck.json")).unwrap()).unwrap()
}

fn write_sidecar(dir: &Path, v: &Value) {
    std::fs::write(
        dir.join("ck.json"),
        serde_json::to_string_pretty(v).unwrap(),
    )
    .unwrap();
}

/// Sets the value at JSON pointer `ptr` (its parent must exist).
fn set(v: &mut Value, ptr: &str, new: Value) {
    let (parent, key) = ptr.rsplit_once('/').unwrap();
    match v.pointer_mut(parent).unwrap() {
        Value::Object(m) => {
            m.insert(key.to_string(), new);
        }
        Value::Array(a) => a[key.parse::<usize>().unwrap()] = new,
        other => panic!("{ptr}: parent is {other}"),
    }
}

fn remove(v: &mut Value, ptr: &str) {
    let (parent, key) = ptr.rsplit_once('/').unwrap();
    v.pointer_mut(parent)
        .unwrap()
        .as_object_mut()
        .unwrap()
        .remove(key);
}

/// Every load path on checkpoint `dir/ck`: each must fail, on one line,
/// naming `file` and `field`. `meta_too`: `load_meta` must fail as well
/// (the sidecar itself is at fault, or does not match its files).
fn assert_rejected(dir: &Path, case: &str, file: &str, field: &str, meta_too: bool) {
    let json = dir.join("ck.json");
    let mut errs = vec![
        (
            "load",
            checkpoint::load(&json, &Device::Cpu)
                .err()
                .map(|e| e.to_string()),
        ),
        (
            "load(.safetensors)",
            checkpoint::load(&dir.join("ck.safetensors"), &Device::Cpu)
                .err()
                .map(|e| e.to_string()),
        ),
        (
            "Policy::load",
            Policy::load(&json).err().map(|e| e.to_string()),
        ),
    ];
    if meta_too {
        errs.push((
            "load_meta",
            checkpoint::load_meta(dir, "ck")
                .err()
                .map(|e| e.to_string()),
        ));
    }
    for (path, e) in errs {
        let e = e.unwrap_or_else(|| panic!("{case}: {path} accepted it"));
        assert!(e.contains(file), "{case}: {path}: {e} does not name {file}");
        assert!(
            e.contains(field),
            "{case}: {path}: {e} does not name {field}"
        );
        assert!(!e.contains('\n'), "{case}: {path}: not one line: {e}");
    }
}

/// An edit of a sidecar's JSON.
type Corruption = Box<dyn Fn(&mut Value)>;

#[test]
fn checkpoint_hostile_sidecars_are_one_line_errors_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    real(d, 1, 3);
    let good = sidecar(d);
    // The real checkpoint loads on every path.
    checkpoint::load(&d.join("ck.json"), &Device::Cpu).unwrap();
    let cases: Vec<(&str, Corruption, &str)> = vec![
        (
            "negative clip",
            Box::new(|v| set(v, "/obs_norm/clip", json!(-1.0))),
            "obs_norm.clip",
        ),
        (
            "zero clip",
            Box::new(|v| set(v, "/obs_norm/clip", json!(0))),
            "obs_norm.clip",
        ),
        (
            "clip of a string",
            Box::new(|v| set(v, "/obs_norm/clip", json!("x"))),
            "obs_norm.clip",
        ),
        (
            "zero std_eps",
            Box::new(|v| set(v, "/obs_norm/std_eps", json!(0.0))),
            "obs_norm.std_eps",
        ),
        (
            "negative var",
            Box::new(|v| set(v, "/obs_norm/var/2", json!(-1.0))),
            "obs_norm.var[2]",
        ),
        (
            "NaN mean (null)",
            Box::new(|v| set(v, "/obs_norm/mean/1", Value::Null)),
            "obs_norm.mean[1]",
        ),
        (
            "short mean",
            Box::new(|v| set(v, "/obs_norm/mean", json!([0.0, 1.0]))),
            "obs_norm.mean",
        ),
        (
            "long var",
            Box::new(|v| set(v, "/obs_norm/var", json!(vec![1.0; 9]))),
            "obs_norm.var",
        ),
        (
            "negative count",
            Box::new(|v| set(v, "/obs_norm/count", json!(-2.0))),
            "obs_norm.count",
        ),
        (
            "hidden size 0",
            Box::new(|v| set(v, "/arch/actor_hidden", json!([0]))),
            "arch.actor_hidden[0]",
        ),
        (
            "hidden size 1e9",
            Box::new(|v| set(v, "/arch/actor_hidden", json!([1_000_000_000u64]))),
            "arch.actor_hidden[0]",
        ),
        (
            "hidden size 2^64",
            Box::new(|v| set(v, "/arch/actor_hidden/0", json!(1e19))),
            "arch.actor_hidden[0]",
        ),
        (
            "negative hidden size",
            Box::new(|v| set(v, "/arch/actor_hidden/0", json!(-8))),
            "arch.actor_hidden[0]",
        ),
        (
            "100 layers",
            Box::new(|v| set(v, "/arch/actor_hidden", json!(vec![8; 100]))),
            "arch.actor_hidden has 100 layers",
        ),
        (
            "huge critic",
            Box::new(|v| set(v, "/arch/critic_hidden", json!([16384, 16384, 16384]))),
            "parameters",
        ),
        (
            "obs_dim 0",
            Box::new(|v| set(v, "/arch/obs_dim", json!(0))),
            "arch.obs_dim",
        ),
        (
            "obs_dim 1e9",
            Box::new(|v| set(v, "/arch/obs_dim", json!(1_000_000_000u64))),
            "arch.obs_dim",
        ),
        (
            "negative init_std",
            Box::new(|v| set(v, "/arch/init_std", json!(-0.5))),
            "arch.init_std",
        ),
        (
            "unknown activation",
            Box::new(|v| set(v, "/arch/activation", json!("gelu"))),
            "arch.activation",
        ),
        (
            "chunk 1e6",
            Box::new(|v| set(v, "/chunk", json!(1_000_000))),
            "chunk",
        ),
        (
            "chunk inconsistent",
            Box::new(|v| set(v, "/chunk", json!(2))),
            "arch.act_dim",
        ),
        (
            "act_dim inconsistent",
            Box::new(|v| set(v, "/arch/act_dim", json!(3))),
            "arch.act_dim",
        ),
        (
            "short lower",
            Box::new(|v| set(v, "/action/lower", json!([-1.0]))),
            "action has",
        ),
        (
            "no names",
            Box::new(|v| set(v, "/action/names", json!([]))),
            "action has",
        ),
        (
            "lower above upper",
            Box::new(|v| set(v, "/action/lower/1", json!(2.0))),
            "action.lower[1]",
        ),
        (
            "action_norm std < 0",
            Box::new(|v| set(v, "/action_norm/std/1", json!(-0.5))),
            "action_norm.std[1]",
        ),
        (
            "action_norm std 0",
            Box::new(|v| set(v, "/action_norm/std/0", json!(0.0))),
            "action_norm.std[0]",
        ),
        (
            "action_norm short",
            Box::new(|v| set(v, "/action_norm/mean", json!([0.0]))),
            "action_norm.mean",
        ),
        (
            "negative lr",
            Box::new(|v| set(v, "/progress/lr", json!(-1.0))),
            "progress.lr",
        ),
        (
            "success 7",
            Box::new(|v| set(v, "/progress/best_success", json!(7.0))),
            "progress.best_success",
        ),
        ("no arch", Box::new(|v| remove(v, "/arch")), "arch"),
        (
            "no obs_norm clip",
            Box::new(|v| remove(v, "/obs_norm/clip")),
            "clip",
        ),
        (
            "wider layer than the tensors",
            Box::new(|v| set(v, "/arch/actor_hidden", json!([9]))),
            "actor.0.weight",
        ),
        (
            "a critic the file lacks",
            Box::new(|v| set(v, "/arch/critic_hidden", json!([8]))),
            "critic.0.weight",
        ),
        (
            "a layer the file lacks",
            Box::new(|v| set(v, "/arch/actor_hidden", json!([8, 8]))),
            "actor.1.weight",
        ),
        (
            "wider observation than the tensors",
            Box::new(|v| {
                set(v, "/arch/obs_dim", json!(5));
                set(v, "/obs_norm/mean", json!(vec![0.0; 5]));
                set(v, "/obs_norm/var", json!(vec![1.0; 5]));
            }),
            "actor.0.weight",
        ),
    ];
    let mut tried = 0;
    for (case, corrupt, field) in &cases {
        let mut v = good.clone();
        corrupt(&mut v);
        write_sidecar(d, &v);
        // Shape disagreements are found in the weights file's header, after
        // the sidecar itself passed.
        let shapes = field.contains('.') && field.contains("weight");
        let file = if shapes { "ck.safetensors" } else { "ck.json" };
        assert_rejected(d, case, file, field, !shapes);
        tried += 1;
    }
    // Not JSON, empty, binary, too large, missing.
    for (case, bytes) in [
        ("not JSON", b"checkpoint? no".to_vec()),
        ("empty", vec![]),
        (
            "truncated JSON",
            serde_json::to_vec(&good).unwrap()[..40].to_vec(),
        ),
        ("binary", vec![0xff, 0xfe, 0x00, 0x7b]),
    ] {
        std::fs::write(d.join("ck.json"), bytes).unwrap();
        assert_rejected(d, case, "ck.json", "", true);
        tried += 1;
    }
    let f = std::fs::File::create(d.join("ck.json")).unwrap();
    f.set_len(checkpoint::MAX_SIDECAR_BYTES + 1).unwrap();
    drop(f);
    assert_rejected(d, "17 MiB sidecar", "ck.json", "bytes", true);
    std::fs::remove_file(d.join("ck.json")).unwrap();
    assert_rejected(d, "missing sidecar", "ck.json", "missing", true);
    tried += 2;
    eprintln!("checkpoint corpus: {tried} crafted sidecars rejected, 0 panics");
    crate::common::figures::report(
        "crafted_checkpoint_sidecars",
        serde_json::json!({ "files": tried, "rejected_in_one_line": tried, "panics": 0 }),
    );
}

/// The safetensors file `header` describes (an 8-byte length, the JSON
/// header, then `data` bytes).
fn safetensors_bytes(header: &Value, data: usize) -> Vec<u8> {
    let h = serde_json::to_vec(header).unwrap();
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.resize(out.len() + data, 0);
    out
}

#[test]
fn checkpoint_hostile_weights_files_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    real(d, 1, 3);
    let good = sidecar(d);
    let weights = std::fs::read(d.join("ck.safetensors")).unwrap();
    let optim = std::fs::read(d.join("ck.optim.safetensors")).unwrap();
    let foreign = {
        let other = Arch {
            actor_hidden: vec![6],
            ..arch()
        };
        let m = ActorCritic::new(&other, 2, &Device::Cpu).unwrap();
        let p = d.join("foreign.safetensors");
        m.store.save(&p).unwrap();
        std::fs::read(p).unwrap()
    };
    let huge = safetensors_bytes(
        &json!({"actor.0.weight": {"dtype": "F32", "shape": [4, 8], "data_offsets": [0, 1u64 << 40]}}),
        16,
    );
    let lying = safetensors_bytes(
        &json!({"actor.0.weight": {"dtype": "F32", "shape": "big"}}),
        0,
    );
    let mut claims_4gib = weights.clone();
    claims_4gib[..8].copy_from_slice(&(4u64 << 30).to_le_bytes());
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "truncated",
            weights[..weights.len() - 10].to_vec(),
            "truncated",
        ),
        ("empty", vec![], "not a safetensors file"),
        (
            "random bytes",
            (0..4096u32)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect(),
            "not a safetensors file",
        ),
        ("header length 4 GiB", claims_4gib, "not a safetensors file"),
        ("foreign model", foreign, "actor.0.weight"),
        ("a 1 TiB tensor", huge, "actor.0.weight"),
        ("header of the wrong kind", lying, "malformed"),
        ("padded", [weights.clone(), vec![0; 64]].concat(), "padded"),
    ];
    // With the sidecar's digests a damaged weights file is found before it
    // is parsed; without them (sidecars from before digests) its header is
    // checked.
    let mut legacy = good.clone();
    remove(&mut legacy, "/files");
    let mut tried = 0;
    for (case, bytes, field) in &cases {
        std::fs::write(d.join("ck.safetensors"), bytes).unwrap();
        write_sidecar(d, &good);
        assert_rejected(
            d,
            case,
            "ck.safetensors",
            "does not match its sidecar",
            true,
        );
        write_sidecar(d, &legacy);
        assert_rejected(d, case, "ck.safetensors", field, false);
        tried += 2;
    }
    std::fs::remove_file(d.join("ck.safetensors")).unwrap();
    write_sidecar(d, &good);
    assert_rejected(
        d,
        "missing weights",
        "ck.safetensors",
        "does not match",
        true,
    );
    write_sidecar(d, &legacy);
    assert_rejected(
        d,
        "missing weights",
        "ck.safetensors",
        "No such file",
        false,
    );
    tried += 2;

    // A damaged optimiser file: caught on resume, never a panic.
    std::fs::write(d.join("ck.safetensors"), &weights).unwrap();
    let model = ActorCritic::new(&arch(), 0, &Device::Cpu).unwrap();
    let mut opt = AdamW::new(model.store.vars(), 1e-3, 0.0).unwrap();
    for (case, bytes) in [
        ("truncated moments", optim[..optim.len() / 2].to_vec()),
        ("weights as moments", weights.clone()),
    ] {
        std::fs::write(d.join("ck.optim.safetensors"), &bytes).unwrap();
        write_sidecar(d, &legacy);
        let e = checkpoint::load_optimizer(d, "ck", &mut opt, 1, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ck.optim.safetensors") && !e.contains('\n'),
            "{case}: {e}"
        );
        write_sidecar(d, &good);
        let e = checkpoint::load_optimizer(d, "ck", &mut opt, 1, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ck.optim.safetensors: does not match") && !e.contains('\n'),
            "{case}: {e}"
        );
        // Inference needs only the weights.
        checkpoint::load(&d.join("ck.json"), &Device::Cpu).unwrap();
        tried += 2;
    }
    std::fs::remove_file(d.join("ck.optim.safetensors")).unwrap();
    checkpoint::load(&d.join("ck.json"), &Device::Cpu).unwrap();
    let e = checkpoint::load_optimizer(d, "ck", &mut opt, 1, &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("ck.optim.safetensors"), "{e}");
    std::fs::write(d.join("ck.optim.safetensors"), &optim).unwrap();
    assert!(checkpoint::load_optimizer(d, "ck", &mut opt, 1, &Device::Cpu).unwrap());
    eprintln!("checkpoint corpus: {tried} crafted weights/optimiser files rejected, 0 panics");
    crate::common::figures::report(
        "crafted_checkpoint_weights",
        serde_json::json!({ "files": tried, "rejected_in_one_line": tried, "panics": 0 }),
    );
}

/// The weights of checkpoint `dir/ck` as loaded, and its `completed`.
fn loaded(dir: &Path) -> (Vec<f32>, usize) {
    let (m, model) = checkpoint::load(&dir.join("ck.json"), &Device::Cpu).unwrap();
    assert_eq!(checkpoint::load_meta(dir, "ck").unwrap(), m);
    let model2 = ActorCritic::new(&arch(), 0, &Device::Cpu).unwrap();
    let mut opt = AdamW::new(model2.store.vars(), 1e-3, 0.0).unwrap();
    assert!(checkpoint::load_optimizer(dir, "ck", &mut opt, 1, &Device::Cpu).unwrap());
    (flat(&model), m.progress.completed)
}

fn flat(m: &ActorCritic) -> Vec<f32> {
    m.store.to_map()["actor.0.weight"]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn checkpoint_every_state_a_crashed_save_leaves_loads_as_old_or_new() {
    // The files of an old (completed 1) and a new (completed 2) save.
    let (old_dir, new_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let old = flat(&real(old_dir.path(), 1, 1));
    let new = flat(&real(new_dir.path(), 2, 2));
    let names = ["ck.safetensors", "ck.optim.safetensors", "ck.json"];
    let read = |d: &Path, n: &str| std::fs::read(d.join(n)).unwrap();
    // A save writes the three temporaries in this order, then renames them
    // in this order. Stage k of 0..=6: the first min(k, 3) temporaries are
    // complete (the next is half written), and the first k - 3 renamed.
    for stage in 0..=6usize {
        for half in [false, true] {
            let dir = tempfile::tempdir().unwrap();
            let d = dir.path();
            for n in names {
                std::fs::write(d.join(n), read(old_dir.path(), n)).unwrap();
            }
            let written = stage.min(3);
            for (i, n) in names.iter().enumerate() {
                let tmp = d.join(format!("{n}.tmp"));
                let bytes = read(new_dir.path(), n);
                if i < written {
                    std::fs::write(&tmp, &bytes).unwrap();
                } else if i == written && half {
                    std::fs::write(&tmp, &bytes[..bytes.len() / 2]).unwrap();
                }
            }
            for n in names.iter().take(stage.saturating_sub(3)) {
                std::fs::rename(d.join(format!("{n}.tmp")), d.join(n)).unwrap();
            }
            let (w, completed) = loaded(d);
            let want = if stage > 3 { (&new, 2) } else { (&old, 1) };
            assert_eq!((&w, completed), want, "stage {stage}, half {half}");
            // The next save finishes or discards it and leaves no temporary.
            real(d, 3, 3);
            assert_eq!(loaded(d).1, 3, "stage {stage}: next save");
            let stray: Vec<_> = std::fs::read_dir(d)
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".tmp"))
                .collect();
            assert!(stray.is_empty(), "stage {stage}: {stray:?}");
        }
    }
    // A pending save over a checkpoint from before digests wins once its
    // files are complete.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for n in names {
        std::fs::write(d.join(n), read(old_dir.path(), n)).unwrap();
    }
    let mut legacy = sidecar(d);
    remove(&mut legacy, "/files");
    write_sidecar(d, &legacy);
    std::fs::write(d.join("ck.json.tmp"), read(new_dir.path(), "ck.json")).unwrap();
    for n in &names[..2] {
        std::fs::write(d.join(n), read(new_dir.path(), n)).unwrap();
    }
    assert_eq!(loaded(d), (new.clone(), 2));
}

/// Names of the checkpoints in `dir` with a committed sidecar, and of
/// those with only temporaries or data files (a first save cut short).
fn checkpoint_names(dir: &Path) -> (BTreeSet<String>, BTreeSet<String>) {
    let mut committed = BTreeSet::new();
    let mut partial = BTreeSet::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let f = e.file_name().to_string_lossy().into_owned();
        let stem = f.trim_end_matches(".tmp");
        let stem = stem
            .strip_suffix(".optim.safetensors")
            .or_else(|| stem.strip_suffix(".safetensors"))
            .or_else(|| stem.strip_suffix(".json"))
            .unwrap_or(stem);
        if f.ends_with(".json") {
            committed.insert(stem.to_string());
        } else {
            partial.insert(stem.to_string());
        }
    }
    partial.retain(|n| !committed.contains(n));
    (committed, partial)
}

/// The temporaries in `dir` with their modification times: a save in
/// flight, or one cut short earlier.
fn temporaries(dir: &Path) -> BTreeSet<(String, std::time::SystemTime)> {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .filter_map(|e| {
            let t = e.metadata().ok()?.modified().ok()?;
            Some((e.file_name().to_string_lossy().into_owned(), t))
        })
        .collect()
}

fn train(data: &Path, cfg: &Path, out: &Path, epochs: usize) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dexbridge"));
    c.args([
        "train", "bc", "--task", "lift", "--json", "--resume", "--epochs",
    ])
    .arg(epochs.to_string())
    .arg("--dataset")
    .arg(data)
    .arg("--out")
    .arg(out)
    .arg("--config")
    .arg(cfg)
    .stdout(Stdio::null())
    .stderr(Stdio::piped());
    c
}

#[test]
fn checkpoint_kill9_during_saves_leaves_loadable_checkpoints_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.h5");
    let mut spec = TaskSpec::new(TaskKind::Lift);
    spec.max_steps = 60;
    write_expert_dataset(&data, &spec, 3, 1, 0.34).unwrap();
    let cfg = dir.path().join("tiny.toml");
    // No simulator evaluation: every epoch is a few milliseconds of
    // training and three checkpoint saves (best, epoch_N, last).
    std::fs::write(
        &cfg,
        "hidden = [16]\nbatch_size = 64\nchunk = 2\neval_every = 0\nsave_every = 1\n",
    )
    .unwrap();
    let out = dir.path().join("run");
    let ck = out.join("checkpoints");
    let seed = crate::common::crash_seed();
    eprintln!("checkpoint kill -9 seed {seed} (set DEXBRIDGE_CRASH_SEED to replay)");
    let mut rng = crate::common::Lcg(seed);
    // 20 by default, so the suite stays quick; more for a stress run.
    let kills: usize = std::env::var("DEXBRIDGE_CRASH_KILLS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| crate::common::figures::cases(20));
    let (mut checked, mut inconsistent, mut mid_save, mut pending) = (0, 0, 0, 0);
    let (mut rounds_saving, mut last_completed) = (0, 0usize);
    let mut absent = BTreeSet::new();
    // Numbered checkpoints are written once: each is checked when it
    // first appears; `best` and `last`, rewritten every epoch, every round.
    let mut seen = BTreeSet::new();
    let mut before = BTreeSet::new();
    for round in 0..kills {
        let mut child = train(&data, &cfg, &out, 1_000_000).spawn().unwrap();
        // Start-up takes some 100 ms; kill anywhere in the first 800.
        std::thread::sleep(Duration::from_micros(rng.below(800_000)));
        child.kill().unwrap();
        child.wait().unwrap();
        let (committed, partial) = checkpoint_names(&ck);
        let tmp = |name: &str| ck.join(format!("{name}.json.tmp")).is_file();
        let now = temporaries(&ck);
        mid_save += usize::from(!now.is_subset(&before));
        before = now;
        absent.extend(partial.iter().cloned());
        for name in &committed {
            let rewritten = name == "best" || name == "last";
            if !rewritten && !seen.insert(name.clone()) {
                continue;
            }
            checked += 1;
            pending += usize::from(tmp(name));
            let load =
                |name: &str| checkpoint::load(&ck.join(format!("{name}.json")), &Device::Cpu);
            let loaded = load(name).and_then(|(m, model)| {
                assert_eq!(checkpoint::load_meta(&ck, name)?, m);
                assert_eq!(model.arch, m.arch);
                // `last` of epoch N holds the very weights saved as
                // `epoch_N` just before it, in the same step: old weights
                // with a new sidecar, or new with old, differ from them.
                if name == "last" && m.progress.completed > 0 {
                    let (_, numbered) = load(&format!("epoch_{:05}", m.progress.completed))?;
                    if numbered.store.to_map().iter().any(|(k, t)| {
                        let own = &model.store.to_map()[k];
                        own.flatten_all().and_then(|a| a.to_vec1::<f32>()).ok()
                            != t.flatten_all().and_then(|b| b.to_vec1::<f32>()).ok()
                    }) {
                        return Err(dexbridge::train::error::TrainError::Checkpoint {
                            path: ck.join("last.safetensors"),
                            detail: format!(
                                "weights differ from epoch_{:05}'s",
                                m.progress.completed
                            ),
                        });
                    }
                }
                Ok(m)
            });
            match loaded {
                Ok(m) if name == "last" => {
                    assert!(
                        m.progress.completed >= last_completed,
                        "round {round}: last went back from {last_completed} to {}",
                        m.progress.completed
                    );
                    if m.progress.completed > last_completed {
                        rounds_saving += 1;
                    }
                    last_completed = m.progress.completed;
                }
                Ok(_) => {}
                Err(e) => {
                    inconsistent += 1;
                    eprintln!("round {round}: {name} does not load: {e}");
                }
            }
        }
        // One cut short before its first commit is absent (no sidecar):
        // loading it is an error or the complete pending checkpoint.
        for name in &partial {
            let _ = checkpoint::load(&ck.join(format!("{name}.safetensors")), &Device::Cpu);
        }
    }
    eprintln!(
        "checkpoint kill -9: {kills} kills ({mid_save} mid-save), {checked} checkpoints \
         checked, {inconsistent} inconsistent, {pending} read with a save in flight, {} \
         cut short before their first commit (absent); last reached epoch {last_completed}",
        absent.len()
    );
    assert_eq!(inconsistent, 0);
    crate::common::figures::report(
        "kill9_checkpoint_saves",
        serde_json::json!({
            "kills": kills,
            "kills_mid_save": mid_save,
            "checkpoints_checked": checked,
            "inconsistent": inconsistent,
            "last_epoch": last_completed,
        }),
    );
    assert!(
        rounds_saving >= 5,
        "too few kills landed after training began ({rounds_saving})"
    );
    // An uninterrupted run resumes from `last` and finishes cleanly.
    let target = last_completed + 2;
    let o = train(&data, &cfg, &out, target).output().unwrap();
    assert!(
        o.status.success(),
        "resume failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let m = checkpoint::load_meta(&ck, "last").unwrap();
    assert_eq!(m.progress.completed, target);
    // Temporaries remain only of saves cut short and never redone; none
    // of unnamed writers, and none of `last`, which the run rewrote.
    let stray: Vec<String> = std::fs::read_dir(&ck)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') || (n.starts_with("last.") && n.ends_with(".tmp")))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");

    // A resume from a damaged `last`, and a config out of range: one line
    // naming the file and the field.
    let mut v: Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("last.json")).unwrap()).unwrap();
    set(&mut v, "/arch/actor_hidden/0", json!(0));
    std::fs::write(ck.join("last.json"), v.to_string()).unwrap();
    let e = one_line_failure(train(&data, &cfg, &out, target + 1));
    assert!(
        e.contains("last.json") && e.contains("arch.actor_hidden[0]"),
        "{e}"
    );
    std::fs::write(&cfg, "hidden = [0]\n").unwrap();
    let e = one_line_failure(train(&data, &cfg, &out, target + 1));
    assert!(e.contains("hidden[0]"), "{e}");
}

/// Runs `cmd`, which must fail with one line `error: ...`; returns it.
fn one_line_failure(mut cmd: Command) -> String {
    let o = cmd.output().unwrap();
    assert!(!o.status.success(), "it succeeded");
    let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(e.lines().count(), 1, "not one line: {e}");
    assert!(e.starts_with("error: "), "{e}");
    e
}

#[test]
fn checkpoint_hostile_eval_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    real(d, 1, 3);
    let good = sidecar(d);
    let eval = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_dexbridge"));
        c.arg("eval")
            .arg(d.join("ck.json"))
            .args(["--task", "lift", "--episodes", "1"]);
        one_line_failure(c)
    };
    let mut v = good.clone();
    set(&mut v, "/obs_norm/clip", json!(-1.0));
    write_sidecar(d, &v);
    let e = eval();
    assert!(e.contains("ck.json") && e.contains("obs_norm.clip"), "{e}");
    write_sidecar(d, &good);
    std::fs::write(d.join("ck.safetensors"), b"not weights").unwrap();
    let e = eval();
    assert!(e.contains("ck.safetensors"), "{e}");
}
