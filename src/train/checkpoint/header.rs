//! A checkpoint's safetensors files: the header (an 8-byte little-endian
//! length, then that much JSON naming each tensor's dtype, shape and byte
//! range) is bounded and checked against the tensors the caller expects
//! and the file's real size before the file is read whole, so a truncated,
//! foreign or crafted file is a one-line error, never a huge allocation;
//! and tensors are serialised in memory, so a save writes (and syncs) its
//! own file rather than the safetensors crate's unnamed temporaries.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use candle_core::{DType, Tensor};
use serde::Deserialize;

use crate::train::error::{io_err, Result, TrainError};

/// Largest safetensors header read (bytes); a checkpoint's names a few
/// dozen tensors in a few KiB.
pub const MAX_HEADER_BYTES: u64 = 1 << 20;

/// One tensor as a safetensors header describes it.
#[derive(Deserialize)]
struct Entry {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

/// Bytes per element of the float dtypes a checkpoint may hold.
fn dtype_bytes(dtype: &str) -> Option<usize> {
    match dtype {
        "F32" => Some(4),
        "F64" => Some(8),
        "F16" | "BF16" => Some(2),
        _ => None,
    }
}

/// The safetensors bytes of `tensors` as F32, in name order, the header
/// padded with spaces to a multiple of 8 bytes as the reference writer does.
pub(super) fn serialize(tensors: &HashMap<String, Tensor>) -> Result<Vec<u8>> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let mut header = serde_json::Map::new();
    let mut data: Vec<u8> = Vec::new();
    for name in names {
        let t = &tensors[name];
        let values: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let start = data.len();
        data.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        header.insert(
            name.clone(),
            serde_json::json!({
                "dtype": "F32",
                "shape": t.dims(),
                "data_offsets": [start, data.len()],
            }),
        );
    }
    let mut head = serde_json::Value::Object(header).to_string().into_bytes();
    head.resize(head.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + head.len() + data.len());
    out.extend_from_slice(&(head.len() as u64).to_le_bytes());
    out.extend_from_slice(&head);
    out.extend_from_slice(&data);
    Ok(out)
}

/// Reads the safetensors file `path` whole after checking its header: it
/// must name exactly the tensors of `expected` (name, shape), each of a
/// float dtype (`F32` only with `f32_only`), with byte ranges that tile the
/// data after the header and end where the file ends. Returns the file's
/// bytes.
pub(super) fn read_checked(
    path: &Path,
    expected: &[(String, Vec<usize>)],
    f32_only: bool,
) -> Result<Vec<u8>> {
    let bad = |detail: String| TrainError::Checkpoint {
        path: path.to_path_buf(),
        detail,
    };
    let mut file = std::fs::File::open(path).map_err(io_err(path))?;
    let file_len = file.metadata().map_err(io_err(path))?.len();
    let mut len8 = [0u8; 8];
    if file_len < 8 {
        return Err(bad(format!(
            "not a safetensors file ({file_len} bytes, shorter than its header length)"
        )));
    }
    file.read_exact(&mut len8).map_err(io_err(path))?;
    let header_len = u64::from_le_bytes(len8);
    if header_len > MAX_HEADER_BYTES || header_len > file_len - 8 {
        return Err(bad(format!(
            "not a safetensors file, or truncated: its header claims {header_len} bytes, \
             the file has {file_len} (headers are at most {MAX_HEADER_BYTES})"
        )));
    }
    // Both bounded above: the cast is exact.
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(io_err(path))?;
    let mut entries: HashMap<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|e| {
            bad(format!(
                "not a safetensors file: its header is not a JSON table of tensors ({e})"
            ))
        })?;
    entries.remove("__metadata__");
    let mut ranges = Vec::with_capacity(entries.len());
    for (name, want) in expected {
        let value = entries.remove(name).ok_or_else(|| {
            bad(format!(
                "lacks tensor {name} that its sidecar's arch implies (a foreign or mismatched file?)"
            ))
        })?;
        let e: Entry = serde_json::from_value(value)
            .map_err(|err| bad(format!("tensor {name}: malformed header entry ({err})")))?;
        if &e.shape != want {
            return Err(bad(format!(
                "tensor {name} has shape {:?}, the sidecar's arch implies {want:?}",
                e.shape
            )));
        }
        let size = dtype_bytes(&e.dtype)
            .filter(|_| !f32_only || e.dtype == "F32")
            .ok_or_else(|| {
                bad(format!(
                    "tensor {name} has dtype {} (expected {})",
                    e.dtype,
                    if f32_only { "F32" } else { "a float type" }
                ))
            })?;
        let bytes = e
            .shape
            .iter()
            .try_fold(size, |a, d| a.checked_mul(*d))
            .ok_or_else(|| bad(format!("tensor {name}: its shape overflows")))?;
        let (start, end) = e.data_offsets;
        if end < start || end - start != bytes {
            return Err(bad(format!(
                "tensor {name}: byte range {start}..{end} does not hold its {bytes} bytes"
            )));
        }
        ranges.push((start, end, name));
    }
    if let Some(extra) = entries.keys().min() {
        return Err(bad(format!(
            "holds tensor {extra}, which its sidecar's arch does not have"
        )));
    }
    ranges.sort();
    let mut at = 0usize;
    for (start, end, name) in &ranges {
        if *start != at {
            return Err(bad(format!(
                "tensor {name} starts at byte {start}, expected {at} (overlapping or gapped data)"
            )));
        }
        at = *end;
    }
    let total = 8 + header_len + at as u64;
    if total != file_len {
        return Err(bad(format!(
            "truncated or padded: its header describes {total} bytes, the file has {file_len}"
        )));
    }
    // The size is checked against the header, itself checked against the
    // tensors the arch implies (bounded by `MAX_PARAMETERS`).
    let mut bytes = Vec::with_capacity(file_len as usize);
    bytes.extend_from_slice(&len8);
    bytes.extend_from_slice(&header);
    file.take(at as u64)
        .read_to_end(&mut bytes)
        .map_err(io_err(path))?;
    if bytes.len() as u64 != file_len {
        return Err(bad("changed while being read".into()));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn serialised_tensors_read_back_through_the_check_and_candle() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let mut map = HashMap::new();
        map.insert(
            "b".to_string(),
            Tensor::from_vec(vec![1.5f32, -2.0, 3.25, 0.0, 7.0, 8.0], (2, 3), &dev).unwrap(),
        );
        map.insert(
            "a".to_string(),
            Tensor::from_vec(vec![4.0f32], 1, &dev).unwrap(),
        );
        let bytes = serialize(&map).unwrap();
        let p = dir.path().join("t.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        let expected = vec![("a".to_string(), vec![1]), ("b".to_string(), vec![2, 3])];
        assert_eq!(read_checked(&p, &expected, true).unwrap(), bytes);
        let back = candle_core::safetensors::load(&p, &dev).unwrap();
        for (k, t) in &map {
            let want: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let got: Vec<f32> = back[k].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!((back[k].dims(), got), (t.dims(), want), "{k}");
        }
        // Another shape, a missing and an extra tensor are errors.
        let wrong = vec![("a".to_string(), vec![2]), ("b".to_string(), vec![2, 3])];
        assert!(read_checked(&p, &wrong, true).is_err());
        assert!(read_checked(&p, &expected[..1], true).is_err());
        let more = [expected.clone(), vec![("c".to_string(), vec![1])]].concat();
        assert!(read_checked(&p, &more, true).is_err());
    }
}
