//! `dexbridge dataset info` on crafted, malformed files (the corpus of
//! `datasets/tests/corpus`): a non-zero exit, one line on stderr naming the
//! file and the problem, no panic, and the files unchanged.
#[path = "../../datasets/tests/integration/corpus/mod.rs"]
mod corpus;
use crate::common::figures;

#[test]
fn dataset_info_refuses_every_crafted_file_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let cases = corpus::build(dir.path());
    assert!(cases.iter().filter(|c| c.via_info).count() >= 10);
    let mut outcomes = serde_json::Map::new();
    for case in cases.iter().filter(|c| c.via_info) {
        for json in [false, true] {
            let before = corpus::snapshot(dir.path());
            let mut args = vec!["dataset", "info", case.path.to_str().unwrap()];
            if json {
                args.push("--json");
            }
            let o = crate::common::run(&args);
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success(), "{}: info succeeded", case.name);
            assert_eq!(o.status.code(), Some(1), "{}: {err}", case.name);
            assert!(o.stdout.is_empty(), "{}: printed a summary", case.name);
            assert_eq!(err.trim_end().lines().count(), 1, "{}: {err}", case.name);
            assert!(err.starts_with("error: "), "{}: {err}", case.name);
            assert!(!err.contains("panicked"), "{}: {err}", case.name);
            assert!(err.contains(case.message), "{}: {err}", case.name);
            assert!(
                corpus::snapshot(dir.path()) == before,
                "{}: info changed a file",
                case.name
            );
            let file = case.path.display().to_string();
            outcomes.insert(
                case.name.to_string(),
                err.trim().replace(&file, "FILE").into(),
            );
        }
    }
    figures::report("crafted_datasets", outcomes.into());
}
