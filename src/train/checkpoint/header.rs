//! Reading a checkpoint's safetensors file safely: the header (an 8-byte
//! little-endian length, then that much JSON naming each tensor's dtype,
//! shape and byte range) is bounded and checked against the tensors the
//! caller expects and the file's real size before the file is read whole,
//! so a truncated, foreign or crafted file is a one-line error, never a
//! huge allocation.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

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
                "not a safetensors file: its header is not JSON ({e})"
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
