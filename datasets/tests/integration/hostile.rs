//! Crafted, malformed files (see `corpus/mod.rs`) opened through the public
//! reader API: each gives its typed, one-line error naming the file and the
//! object, nothing panics or aborts, and no file is changed by the attempt.
use std::path::Path;

use dexbridge_datasets::curation;
use dexbridge_datasets::hdf5;
use dexbridge_datasets::{Dataset, DatasetError, Recorder};

use crate::corpus;
use corpus::{Case, RawBool};

/// Opens a dataset and reads everything a user of the library can: every
/// key of every episode, the filter keys and the summary.
fn read_everything(p: &Path) -> Result<(), DatasetError> {
    let ds = Dataset::open(p)?;
    for d in ds.demos() {
        ds.read_episode(&d.name)?;
        ds.read_key(&d.name, "actions")?;
    }
    for m in ds.mask_names() {
        ds.mask(&m)?;
    }
    curation::info(&ds)?;
    Ok(())
}

fn check(case: &Case, e: &DatasetError) {
    let text = e.to_string();
    assert!((case.is)(e), "{}: wrong variant: {e:?}", case.name);
    assert!(
        text.contains(case.message),
        "{}: {text:?} lacks {:?}",
        case.name,
        case.message
    );
    assert_eq!(text.lines().count(), 1, "{}: {text:?}", case.name);
}

#[test]
fn every_crafted_file_gives_its_typed_error_and_stays_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let cases = corpus::build(dir.path());
    for case in &cases {
        let before = corpus::snapshot(dir.path());
        let e = read_everything(&case.path).expect_err(case.name);
        check(case, &e);
        if case.via_info {
            // The same error already on open or from the summary.
            let e = Dataset::open(&case.path)
                .and_then(|ds| curation::info(&ds).map(drop))
                .expect_err(case.name);
            check(case, &e);
        }
        assert!(
            corpus::snapshot(dir.path()) == before,
            "{}: reading changed a file",
            case.name
        );
    }
}

#[test]
fn an_orphan_whose_success_byte_is_2_is_not_adopted() {
    // A crash between episode file and manifest leaves an unlisted episode
    // file, which the next writer adopts: one whose `success` is stored as
    // the byte 2 (undefined behaviour if read as a Rust bool) is skipped.
    let dir = tempfile::tempdir().unwrap();
    let p = corpus::good(dir.path());
    let orphan = corpus::episode(&p, 2);
    std::fs::copy(corpus::episode(&p, 1), &orphan).unwrap();
    {
        let f = corpus::rw(&orphan);
        corpus::replace_attr(&f.group("demo").unwrap(), "success", &RawBool(2));
    }
    let before = corpus::snapshot(dir.path());
    let r = Recorder::open(&p).unwrap();
    assert_eq!(r.len(), 2, "the damaged orphan was adopted");
    drop(r);
    assert!(corpus::snapshot(dir.path()) == before);
    // A well-formed orphan beside it is still adopted.
    std::fs::copy(corpus::episode(&p, 1), corpus::episode(&p, 3)).unwrap();
    assert_eq!(Recorder::open(&p).unwrap().len(), 3);
}

#[test]
fn a_link_name_that_is_not_utf8_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = corpus::good(dir.path());
    {
        let f = corpus::rw(&p);
        let m = f.group("mask").unwrap();
        m.new_dataset::<hdf5::types::FixedAscii<32>>()
            .shape(0)
            .create("ok")
            .unwrap();
        let id = m.id();
        // SAFETY: `id` is the open mask group; both names are NUL-terminated.
        let r = hdf5::sync::sync(|| unsafe {
            hdf5_sys::h5l::H5Lcreate_hard(
                id,
                c"ok".as_ptr(),
                id,
                c"tr\xffin".as_ptr(),
                hdf5_sys::h5p::H5P_DEFAULT,
                hdf5_sys::h5p::H5P_DEFAULT,
            )
        });
        assert!(r >= 0);
    }
    let before = corpus::snapshot(dir.path());
    let e = Dataset::open(&p).err().unwrap();
    assert!(matches!(e, DatasetError::NotUtf8 { .. }), "{e:?}");
    assert!(
        e.to_string()
            .ends_with("d.h5: a link name in mask is not valid UTF-8"),
        "{e}"
    );
    assert!(corpus::snapshot(dir.path()) == before);
}
