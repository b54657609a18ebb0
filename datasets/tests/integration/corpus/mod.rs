//! A corpus of crafted, malformed datasets, shared by the crate-level tests
//! (`datasets/tests/hostile.rs`) and the CLI tests (`tests/dataset_hostile.rs`).
//! Each case starts from a good two-episode recording and damages one thing
//! with the `hdf5` crate, writing bytes our writer never would.
#![allow(dead_code)] // each test crate uses its own subset

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dexbridge_datasets::hdf5::types::{FixedAscii, TypeDescriptor, VarLenAscii, VarLenUnicode};
use dexbridge_datasets::hdf5::{self, H5Type};
use dexbridge_datasets::{synthetic, DatasetError, Recorder, Source};

/// Steps of each recorded episode.
pub const STEPS: usize = 40;

/// A byte stored under HDF5's boolean enum type, whatever its value.
#[repr(transparent)]
pub struct RawBool(pub u8);

// SAFETY: one byte, the storage of the 1-byte enum `Boolean` describes.
unsafe impl H5Type for RawBool {
    fn type_descriptor() -> TypeDescriptor {
        TypeDescriptor::Boolean
    }
}

/// Bytes stored under HDF5's variable-length UTF-8 string type, unchecked.
#[repr(transparent)]
pub struct RawUnicode(VarLenAscii);

// SAFETY: the same pointer-to-C-string layout as `VarLenUnicode`.
unsafe impl H5Type for RawUnicode {
    fn type_descriptor() -> TypeDescriptor {
        TypeDescriptor::VarLenUnicode
    }
}

impl RawUnicode {
    /// Any bytes (without NUL), e.g. invalid UTF-8.
    pub fn new(bytes: &[u8]) -> Self {
        // SAFETY: VarLenAscii only copies the bytes; they are never read as
        // `str` on this side.
        Self(unsafe { VarLenAscii::from_ascii_unchecked(bytes) })
    }
}

/// One crafted input.
pub struct Case {
    /// Short name (also its folder).
    pub name: &'static str,
    /// The file to open.
    pub path: PathBuf,
    /// Whether `dataset info` reaches the damage (it reads the index and the
    /// first demo's observation shapes only).
    pub via_info: bool,
    /// Text the one-line error must contain.
    pub message: &'static str,
    /// The error variant the library must return.
    pub is: fn(&DatasetError) -> bool,
}

/// Records a good two-episode dataset `dir/d.h5` and returns its path.
pub fn good(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join("d.h5");
    let mut r = Recorder::create(&p, synthetic::env_args()).unwrap();
    for i in 0..2 {
        r.append(&synthetic::episode(i, STEPS, Source::Teleop))
            .unwrap();
    }
    p
}

/// The episode file of demo `n` beside manifest `p`.
pub fn episode(p: &Path, n: u64) -> PathBuf {
    p.with_extension("h5.d").join(format!("demo_{n}.h5"))
}

pub fn rw(p: &Path) -> hdf5::File {
    hdf5::File::open_rw(p).unwrap()
}

pub fn replace_attr<T: H5Type>(loc: &hdf5::Location, name: &str, v: &T) {
    if loc.attr_names().unwrap().iter().any(|a| a == name) {
        loc.delete_attr(name).unwrap();
    }
    loc.new_attr::<T>()
        .create(name)
        .unwrap()
        .write_scalar(v)
        .unwrap();
}

fn replace_u64s(g: &hdf5::Group, name: &str, v: &[u64]) {
    g.unlink(name).unwrap();
    g.new_dataset::<u64>()
        .shape(v.len())
        .create(name)
        .unwrap()
        .write_raw(v)
        .unwrap();
}

/// A chunked f32 dataset declaring `shape` with no data written (HDF5
/// allocates chunks lazily, so the file stays tiny).
fn declare_f32(g: &hdf5::Group, name: &str, shape: (usize, usize)) {
    g.unlink(name).unwrap();
    g.new_dataset::<f32>()
        .shape(shape)
        .chunk((1024, shape.1))
        .create(name)
        .unwrap();
}

fn truncate(p: &Path) {
    let bytes = std::fs::read(p).unwrap();
    std::fs::write(p, &bytes[..bytes.len() / 2]).unwrap();
}

/// Builds every case under `dir` (one folder each).
pub fn build(dir: &Path) -> Vec<Case> {
    let mut cases = Vec::new();
    let mut add = |name: &'static str,
                   via_info: bool,
                   message: &'static str,
                   is: fn(&DatasetError) -> bool,
                   damage: &dyn Fn(&Path) -> PathBuf| {
        let p = good(&dir.join(name));
        let path = damage(&p);
        cases.push(Case {
            name,
            path,
            via_info,
            message,
            is,
        });
    };

    add(
        "index_success_2",
        true,
        "d.h5: index/success of demo_1 holds 2, expected 0 or 1",
        |e| matches!(e, DatasetError::BadValue { .. }),
        &|p| {
            let f = rw(p);
            let idx = f.group("index").unwrap();
            idx.unlink("success").unwrap();
            idx.new_dataset::<u8>()
                .shape(2)
                .create("success")
                .unwrap()
                .write_raw(&[1u8, 2])
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "index_success_bool_enum_2",
        true,
        "d.h5: index/success of demo_0 holds 2, expected 0 or 1",
        |e| matches!(e, DatasetError::BadValue { .. }),
        &|p| {
            let f = rw(p);
            let idx = f.group("index").unwrap();
            idx.unlink("success").unwrap();
            idx.new_dataset::<RawBool>()
                .shape(2)
                .create("success")
                .unwrap()
                .write_raw(&[RawBool(2), RawBool(0)])
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "index_source_unknown",
        true,
        "d.h5: index/source of demo_1 holds \"robot\", expected teleop, synthetic or policy",
        |e| matches!(e, DatasetError::BadValue { .. }),
        &|p| {
            let f = rw(p);
            let idx = f.group("index").unwrap();
            idx.unlink("source").unwrap();
            let v: Vec<VarLenUnicode> = ["teleop", "robot"].map(|s| s.parse().unwrap()).to_vec();
            idx.new_dataset::<VarLenUnicode>()
                .shape(2)
                .create("source")
                .unwrap()
                .write_raw(&v)
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "env_args_not_utf8",
        true,
        "d.h5: data attribute env_args is not valid UTF-8",
        |e| matches!(e, DatasetError::NotUtf8 { .. }),
        &|p| {
            let f = rw(p);
            replace_attr(
                &f.group("data").unwrap(),
                "env_args",
                &RawUnicode::new(b"{\"env_name\": \"\xff\xfe\"}"),
            );
            p.to_path_buf()
        },
    );
    add(
        "index_operator_not_utf8",
        true,
        "d.h5: index/operator of demo_0 is not valid UTF-8",
        |e| matches!(e, DatasetError::NotUtf8 { .. }),
        &|p| {
            let f = rw(p);
            let idx = f.group("index").unwrap();
            idx.unlink("operator").unwrap();
            idx.new_dataset::<RawUnicode>()
                .shape(2)
                .create("operator")
                .unwrap()
                .write_raw(&[RawUnicode::new(b"op\xc3\x28"), RawUnicode::new(b"ok")])
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "mask_not_utf8",
        true,
        "d.h5: mask/train element 1 is not valid UTF-8",
        |e| matches!(e, DatasetError::NotUtf8 { .. }),
        &|p| {
            let f = rw(p);
            let m = f.group("mask").unwrap();
            // SAFETY: FixedAscii only copies the bytes.
            let v = unsafe {
                [
                    FixedAscii::<32>::from_ascii_unchecked(b"demo_0"),
                    FixedAscii::<32>::from_ascii_unchecked(b"demo_\xff"),
                ]
            };
            m.new_dataset::<FixedAscii<32>>()
                .shape(2)
                .create("train")
                .unwrap()
                .write_raw(&v)
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "obs_shape_over_bound",
        true,
        "d.h5: data/demo_0/obs/arm_joint_pos: shape [1099511627776, 6] declares 6597069766656 elements, more than the 2147483648 (2^31)",
        |e| matches!(e, DatasetError::BadShape { .. }),
        &|p| {
            let f = rw(&episode(p, 0));
            declare_f32(&f.group("demo/obs").unwrap(), "arm_joint_pos", (1 << 40, 6));
            p.to_path_buf()
        },
    );
    add(
        "actions_shape_over_storage",
        false,
        "d.h5: data/demo_1/actions: shape [1048576, 21] needs 88080384 bytes but the file stores 0",
        |e| matches!(e, DatasetError::BadShape { .. }),
        &|p| {
            let f = rw(&episode(p, 1));
            declare_f32(&f.group("demo").unwrap(), "actions", (1 << 20, 21));
            p.to_path_buf()
        },
    );
    add(
        "index_column_over_bound",
        true,
        "d.h5: index/seed: shape [8589934592] declares 8589934592 elements, more than the 2147483648 (2^31)",
        |e| matches!(e, DatasetError::BadShape { .. }),
        &|p| {
            let f = rw(p);
            let idx = f.group("index").unwrap();
            idx.unlink("seed").unwrap();
            idx.new_dataset::<u64>()
                .shape(1usize << 33)
                .chunk(1024)
                .create("seed")
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "obs_external_link",
        true,
        "d.h5: data/demo_0/obs/elsewhere: a soft or external link is not supported",
        |e| matches!(e, DatasetError::Unsupported { .. }),
        &|p| {
            let f = rw(&episode(p, 0));
            f.group("demo/obs")
                .unwrap()
                .link_external("demo_1.h5", "/demo/obs/arm_joint_pos", "elsewhere")
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "index_count_disagrees",
        true,
        "d.h5: index/demo has 2 rows, but index attribute count says 3",
        |e| matches!(e, DatasetError::RowMismatch { .. }),
        &|p| {
            let f = rw(p);
            replace_attr(&f.group("index").unwrap(), "count", &3u64);
            p.to_path_buf()
        },
    );
    add(
        "index_count_huge",
        true,
        "d.h5: index/demo has 2 rows, but index attribute count says 4611686018427387904",
        |e| matches!(e, DatasetError::RowMismatch { .. }),
        &|p| {
            let f = rw(p);
            replace_attr(&f.group("index").unwrap(), "count", &(1u64 << 62));
            p.to_path_buf()
        },
    );
    add(
        "index_num_samples_disagrees",
        true,
        "has 40 rows, but index/num_samples of demo_0 says 41",
        |e| matches!(e, DatasetError::RowMismatch { .. }),
        &|p| {
            let f = rw(p);
            replace_u64s(
                &f.group("index").unwrap(),
                "num_samples",
                &[STEPS as u64 + 1, STEPS as u64],
            );
            p.to_path_buf()
        },
    );
    add(
        "missing_index_success",
        true,
        "d.h5: index/success is missing",
        |e| matches!(e, DatasetError::Missing { .. }),
        &|p| {
            rw(p).group("index").unwrap().unlink("success").unwrap();
            p.to_path_buf()
        },
    );
    add(
        "missing_obs_group",
        true,
        "d.h5: data/demo_0/obs is missing",
        |e| matches!(e, DatasetError::Missing { .. }),
        &|p| {
            rw(&episode(p, 0))
                .group("demo")
                .unwrap()
                .unlink("obs")
                .unwrap();
            p.to_path_buf()
        },
    );
    add(
        "truncated_manifest",
        true,
        "d.h5: corrupt or truncated HDF5 file",
        |e| matches!(e, DatasetError::Corrupt { .. }),
        &|p| {
            truncate(p);
            p.to_path_buf()
        },
    );
    add(
        "truncated_episode",
        true,
        "demo_0.h5: corrupt or truncated HDF5 file",
        |e| matches!(e, DatasetError::Corrupt { .. }),
        &|p| {
            truncate(&episode(p, 0));
            p.to_path_buf()
        },
    );
    add(
        "foreign_hdf5",
        true,
        "foreign.h5: not a dexbridge dataset",
        |e| matches!(e, DatasetError::Foreign { .. }),
        &|p| {
            let out = p.with_file_name("foreign.h5");
            let f = hdf5::File::create(&out).unwrap();
            let data = f.create_group("data").unwrap();
            data.create_group("demo_0").unwrap();
            let v: VarLenUnicode = "{}".parse().unwrap();
            replace_attr(&data, "env_args", &v);
            out
        },
    );
    add(
        "not_hdf5",
        true,
        "notes.h5: not an HDF5 file",
        |e| matches!(e, DatasetError::NotHdf5 { .. }),
        &|p| {
            let out = p.with_file_name("notes.h5");
            std::fs::write(&out, b"\x89HDF but not really, just text\n").unwrap();
            out
        },
    );
    cases
}

/// Every file under `dir` and its bytes (to check an attempt changed nothing).
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}
